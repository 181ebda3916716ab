// diffrefiner C++17 wrapper over the C API (include/diffrefiner.h).
//
// diffrefiner::Planner owns aligned storage for one context. Errors:
//  - the constructor throws diffrefiner::Error (status in .status()) when
//    dr_init fails: a Planner always holds a usable context;
//  - plan() / refine() never throw: a control loop must always get a
//    trajectory. They return the dr_plan_output, which on any error holds
//    the braking fallback (out.flags & DR_FLAG_FALLBACK, out.status = the error).
//  - perception() / proposal() return the status.
// The weight bytes are read in place: they must outlive the Planner.
// A Planner is movable, not copyable; one Planner per thread at a time (a
// call while another runs on the same Planner returns DR_ERR_BUSY, and
// plan() / refine() the fallback with that status).
#ifndef DIFFREFINER_HPP
#define DIFFREFINER_HPP

#include "diffrefiner.h"

#include <cstddef>
#include <cstdint>
#include <memory>
#include <new>
#include <stdexcept>
#include <string>
#include <utility>

namespace diffrefiner {

class Error : public std::runtime_error {
  public:
    explicit Error(dr_status s) : std::runtime_error(dr_status_str(s)), status_(s) {}
    dr_status status() const noexcept { return status_; }

  private:
    dr_status status_;
};

// State of the traffic signal governing the route (dr_ego_status::signal_state).
// Unknown: no signal ahead, or the signal pipeline failed (the planner then
// gets no signal features; the distance is ignored).
enum class SignalState : std::uint32_t {
    Unknown = DR_SIGNAL_UNKNOWN,
    Red = DR_SIGNAL_RED,
    Amber = DR_SIGNAL_AMBER,
    Green = DR_SIGNAL_GREEN,
};

// An ego status (ego frame: x forward, y left; m/s, m/s²; command one of
// DR_COMMAND_*); stop_distance_m is along the route to the stop line.
inline dr_ego_status make_ego(float vx, float vy, float ax, float ay, std::uint32_t command,
                              SignalState signal = SignalState::Unknown,
                              float stop_distance_m = 0.0f) noexcept {
    dr_ego_status e{};
    e.velocity[0] = vx;
    e.velocity[1] = vy;
    e.acceleration[0] = ax;
    e.acceleration[1] = ay;
    e.command = command;
    e.signal_state = static_cast<std::uint32_t>(signal);
    e.stop_distance_m = stop_distance_m;
    return e;
}

// `ego` with its signal replaced (e.g. from this tick's signal pipeline).
inline dr_ego_status with_signal(dr_ego_status ego, SignalState signal,
                                 float stop_distance_m = 0.0f) noexcept {
    ego.signal_state = static_cast<std::uint32_t>(signal);
    ego.stop_distance_m = stop_distance_m;
    return ego;
}

// The signal state of `ego` (may be a value outside the enumerators: the C
// API refuses those with DR_ERR_EGO_OUT_OF_RANGE).
inline SignalState signal_state(const dr_ego_status &ego) noexcept {
    return static_cast<SignalState>(ego.signal_state);
}

class Planner {
  public:
    // Any blob (F32, F16, I8); the storage is what this blob needs.
    Planner(const std::uint8_t *weights, std::size_t weights_len)
        : size_(context_size(weights, weights_len)),
          mem_(static_cast<unsigned char *>(
                   ::operator new(size_, std::align_val_t(dr_context_align()))),
               Free{}) {
        dr_status s = dr_init(mem_.get(), size_, weights, weights_len, &ctx_);
        if (s != DR_OK) throw Error(s);
    }

    // Moving hands over the storage (the context stays where it is; a C
    // context may also be memcpy'd, see docs/FFI.md) and leaves the source
    // empty.
    Planner(Planner &&o) noexcept : size_(o.size_), mem_(std::move(o.mem_)), ctx_(o.ctx_) {
        o.ctx_ = nullptr;
    }
    Planner &operator=(Planner &&o) noexcept {
        if (this != &o) {
            if (ctx_) dr_release(ctx_);
            size_ = o.size_;
            mem_ = std::move(o.mem_);
            ctx_ = o.ctx_;
            o.ctx_ = nullptr;
        }
        return *this;
    }
    Planner(const Planner &) = delete;
    Planner &operator=(const Planner &) = delete;
    ~Planner() {
        if (ctx_) dr_release(ctx_);
    }

    dr_plan_output plan(const std::uint8_t *raster, std::size_t raster_len, const dr_ego_status &ego,
                        std::uint32_t ddim_steps = 1, bool safety_filter = false) noexcept {
        dr_plan_output out;
        dr_plan_options opts{ddim_steps, static_cast<std::uint32_t>(safety_filter ? DR_SAFETY_FILTER_ON : DR_SAFETY_FILTER_OFF)};
        dr_plan(ctx_, raster, raster_len, &ego, &opts, &out);
        return out;
    }

    // The time-sliced plan (docs/FFI.md "Time-sliced plan"): plan_begin,
    // then plan_step(out) once per tick while it returns DR_PLAN_PENDING;
    // the last step fills `out` exactly as plan() would (the fallback on an
    // error, DR_ERR_PLAN_STATE without a plan in progress).
    dr_status plan_begin(const std::uint8_t *raster, std::size_t raster_len, const dr_ego_status &ego,
                         std::uint32_t ddim_steps = 1, bool safety_filter = false) noexcept {
        dr_plan_options opts{ddim_steps, static_cast<std::uint32_t>(safety_filter ? DR_SAFETY_FILTER_ON : DR_SAFETY_FILTER_OFF)};
        return dr_plan_begin(ctx_, raster, raster_len, &ego, &opts);
    }
    dr_status plan_step(dr_plan_output &out) noexcept { return dr_plan_step(ctx_, &out); }

    dr_status perception(const std::uint8_t *raster, std::size_t raster_len,
                         const dr_ego_status &ego) noexcept {
        return dr_perception(ctx_, raster, raster_len, &ego);
    }
    dr_status proposal() noexcept { return dr_proposal(ctx_); }
    dr_plan_output refine(std::uint32_t ddim_steps = 1, bool safety_filter = false) noexcept {
        dr_plan_output out;
        dr_plan_options opts{ddim_steps, static_cast<std::uint32_t>(safety_filter ? DR_SAFETY_FILTER_ON : DR_SAFETY_FILTER_OFF)};
        dr_refine(ctx_, &opts, &out);
        return out;
    }

    static std::string version() { return dr_version(nullptr, nullptr, nullptr); }

  private:
    static std::size_t context_size(const std::uint8_t *weights, std::size_t weights_len) {
        std::size_t n = 0;
        dr_status s = dr_context_size_for(weights, weights_len, &n);
        if (s != DR_OK) throw Error(s);
        return n;
    }
    struct Free {
        void operator()(unsigned char *p) const noexcept {
            ::operator delete(p, std::align_val_t(dr_context_align()));
        }
    };
    std::size_t size_;
    std::unique_ptr<unsigned char, Free> mem_;
    dr_context *ctx_ = nullptr;
};

}  // namespace diffrefiner

#endif
