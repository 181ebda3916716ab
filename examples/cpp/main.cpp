// C++17 control loop with the RAII wrapper (include/diffrefiner.hpp): the
// same ticks and the same output as examples/c/control_loop.c.
//
//   control_loop_cpp [WEIGHTS [DEMO_DIR]]
#include "diffrefiner.hpp"

#include <cinttypes>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iterator>
#include <string>
#include <vector>

namespace {

constexpr int kTicks = 20;
constexpr int kTickHz = 10;
const char *const kScenes[] = {"straight", "left_turn", "right_turn", "curve", "stop"};
constexpr std::size_t kNumScenes = sizeof kScenes / sizeof kScenes[0];

std::vector<std::uint8_t> read_file(const std::string &path) {
    std::ifstream f(path, std::ios::binary);
    if (!f) throw std::runtime_error("cannot read " + path);
    return {std::istreambuf_iterator<char>(f), std::istreambuf_iterator<char>()};
}

std::uint32_t bits(float v) {
    std::uint32_t u;
    std::memcpy(&u, &v, sizeof u);
    return u;
}

// 64-bit FNV-1a as in control_loop.c.
void fnv_u32(std::uint64_t &h, std::uint32_t v) {
    for (int i = 0; i < 4; i++) {
        h ^= (v >> (8 * i)) & 0xffu;
        h *= UINT64_C(0x100000001b3);
    }
}

std::uint64_t output_hash(const dr_plan_output &o) {
    std::uint64_t h = UINT64_C(0xcbf29ce484222325);
    for (const auto &c : o.candidates)
        for (const auto &p : c) {
            fnv_u32(h, bits(p.x));
            fnv_u32(h, bits(p.y));
            fnv_u32(h, bits(p.heading));
        }
    for (float s : o.scores) fnv_u32(h, bits(s));
    fnv_u32(h, o.selected);
    return h;
}

void print_plan(int tick, const char *scene, const dr_plan_output &o) {
    const dr_pose *t = o.candidates[o.selected < DR_NUM_CANDIDATES ? o.selected : 0];
    std::printf("tick %d t=%.1f scene %s status %d (%s) flags %" PRIu32 " selected %" PRIu32
                " steps %" PRIu32 " rejected %05" PRIx32 " hash %016" PRIx64 "\n",
                tick, static_cast<double>(tick) / kTickHz, scene, static_cast<int>(o.status),
                dr_status_str(o.status), o.flags, o.selected, o.steps, o.safety_rejected, output_hash(o));
    std::printf("  traj");
    for (int k = 0; k < DR_TRAJ_POSES; k++)
        std::printf(" %08" PRIx32 ",%08" PRIx32 ",%08" PRIx32, bits(t[k].x), bits(t[k].y),
                    bits(t[k].heading));
    std::printf("\n  xy  ");
    for (int k = 0; k < DR_TRAJ_POSES; k++)
        std::printf(" (%.2f, %.2f)", static_cast<double>(t[k].x), static_cast<double>(t[k].y));
    std::printf("\n");
}

struct Scene {
    std::vector<std::uint8_t> bytes;
    const std::uint8_t *raster = nullptr;
    std::size_t raster_len = 0;
    dr_ego_status ego{};
};

}  // namespace

int main(int argc, char **argv) {
    try {
        const std::string weights_path = argc > 1 ? argv[1] : "weights/diffrefiner-f32.bin";
        const std::string demo_dir = argc > 2 ? argv[2] : "weights/demo";
        std::printf("diffrefiner %s\n", diffrefiner::Planner::version().c_str());
        const std::vector<std::uint8_t> weights = read_file(weights_path);
        std::vector<Scene> scenes(kNumScenes);
        for (std::size_t i = 0; i < kNumScenes; i++) {
            Scene &s = scenes[i];
            s.bytes = read_file(demo_dir + "/" + kScenes[i] + ".bin");
            if (dr_scene_from_blob(s.bytes.data(), s.bytes.size(), &s.raster, &s.raster_len, &s.ego) !=
                DR_OK)
                throw std::runtime_error(std::string("bad scene ") + kScenes[i]);
        }
        diffrefiner::Planner planner(weights.data(), weights.size());
        int rc = 0;
        for (int tick = 0; tick < kTicks; tick++) {
            const std::size_t n = static_cast<std::size_t>(tick) % kNumScenes;
            const std::uint32_t steps = (tick / kTickHz) % 2 ? 2 : 1;
            // With the runtime safety filter, as the C example. Odd ticks
            // plan time-sliced (plan_begin + plan_step until done): the
            // output must be the C example's bit for bit all the same.
            dr_plan_output out;
            if (tick % 2 == 0) {
                out = planner.plan(scenes[n].raster, scenes[n].raster_len, scenes[n].ego, steps, true);
            } else if (planner.plan_begin(scenes[n].raster, scenes[n].raster_len, scenes[n].ego, steps,
                                          true) != DR_OK) {
                rc = 1;
                continue;
            } else {
                while (planner.plan_step(out) == DR_PLAN_PENDING) {
                }
            }
            if (out.status != DR_OK) rc = 1;
            print_plan(tick, kScenes[n], out);
        }
        const Scene &s = scenes[0];
        const dr_plan_output out = planner.plan(s.raster, s.raster_len - 1, s.ego, 2, true);
        print_plan(kTicks, "straight/truncated", out);
        if (out.status != DR_ERR_RASTER_LENGTH || !(out.flags & DR_FLAG_FALLBACK)) rc = 1;
        // A signal state outside DR_SIGNAL_* is refused like a bad command.
        const dr_ego_status bad = diffrefiner::with_signal(
            s.ego, static_cast<diffrefiner::SignalState>(DR_SIGNAL_GREEN + 1), 20.0f);
        const dr_plan_output b = planner.plan(s.raster, s.raster_len, bad, 2, true);
        std::printf("bad signal state: status %d (%s) flags %" PRIu32 "\n", static_cast<int>(b.status),
                    dr_status_str(b.status), b.flags);
        if (b.status != DR_ERR_EGO_OUT_OF_RANGE || !(b.flags & DR_FLAG_FALLBACK)) rc = 1;
        return rc;
    } catch (const std::exception &e) {
        std::fprintf(stderr, "error: %s\n", e.what());
        return 1;
    }
}
