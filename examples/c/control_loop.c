/*
 * C99 control loop over the diffrefiner C API: loads the weights and the
 * demo scenes, plans one scene per 10 Hz tick (simulated with a tick
 * counter), prints every plan, then shows the fallback on a bad input.
 *
 *   control_loop [WEIGHTS [DEMO_DIR]]
 *   (defaults: weights/diffrefiner-f32.bin, weights/demo; any blob works:
 *   F32, F16 or I8 weights, e.g. weights/diffrefiner-int8.bin)
 *
 * Floats are printed as IEEE-754 bit patterns (hex) next to decimals, so
 * the output can be compared bit for bit (ffi/tests/c_examples.rs).
 */
#include "diffrefiner.h"

#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define TICKS 20
#define TICK_HZ 10

static const char *const SCENES[] = {"straight", "left_turn", "right_turn", "curve", "stop"};
#define NUM_SCENES (sizeof SCENES / sizeof SCENES[0])

static uint8_t *read_file(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    uint8_t *buf = NULL;
    long n;
    if (!f) return NULL;
    if (fseek(f, 0, SEEK_END) == 0 && (n = ftell(f)) >= 0 && fseek(f, 0, SEEK_SET) == 0) {
        buf = malloc(n > 0 ? (size_t)n : 1);
        if (buf && fread(buf, 1, (size_t)n, f) != (size_t)n) {
            free(buf);
            buf = NULL;
        }
        *len = (size_t)n;
    }
    fclose(f);
    return buf;
}

static uint32_t bits(float v) {
    uint32_t u;
    memcpy(&u, &v, sizeof u);
    return u;
}

/* 64-bit FNV-1a over every candidate's poses (x, y, heading), the scores
 * (f32 little-endian) and `selected` (u32 little-endian). */
static void fnv_u32(uint64_t *h, uint32_t v) {
    int i;
    for (i = 0; i < 4; i++) {
        *h ^= (v >> (8 * i)) & 0xffu;
        *h *= UINT64_C(0x100000001b3);
    }
}

static uint64_t output_hash(const dr_plan_output *o) {
    uint64_t h = UINT64_C(0xcbf29ce484222325);
    int c, k;
    for (c = 0; c < DR_NUM_CANDIDATES; c++)
        for (k = 0; k < DR_TRAJ_POSES; k++) {
            fnv_u32(&h, bits(o->candidates[c][k].x));
            fnv_u32(&h, bits(o->candidates[c][k].y));
            fnv_u32(&h, bits(o->candidates[c][k].heading));
        }
    for (c = 0; c < DR_NUM_CANDIDATES; c++) fnv_u32(&h, bits(o->scores[c]));
    fnv_u32(&h, o->selected);
    return h;
}

static void print_plan(int tick, const char *scene, const dr_plan_output *o) {
    const dr_pose *t = o->candidates[o->selected < DR_NUM_CANDIDATES ? o->selected : 0];
    int k;
    printf("tick %d t=%.1f scene %s status %d (%s) flags %" PRIu32 " selected %" PRIu32
           " steps %" PRIu32 " rejected %05" PRIx32 " hash %016" PRIx64 "\n",
           tick, (double)tick / TICK_HZ, scene, (int)o->status, dr_status_str(o->status), o->flags,
           o->selected, o->steps, o->safety_rejected, output_hash(o));
    printf("  traj");
    for (k = 0; k < DR_TRAJ_POSES; k++)
        printf(" %08" PRIx32 ",%08" PRIx32 ",%08" PRIx32, bits(t[k].x), bits(t[k].y), bits(t[k].heading));
    printf("\n  xy  ");
    for (k = 0; k < DR_TRAJ_POSES; k++) printf(" (%.2f, %.2f)", (double)t[k].x, (double)t[k].y);
    printf("\n");
}

int main(int argc, char **argv) {
    const char *weights_path = argc > 1 ? argv[1] : "weights/diffrefiner-f32.bin";
    const char *demo_dir = argc > 2 ? argv[2] : "weights/demo";
    uint8_t *scene_bytes[NUM_SCENES];
    size_t scene_len[NUM_SCENES], weights_len = 0, align = dr_context_align(), size = 0;
    uint8_t *weights, *raw;
    void *mem;
    dr_context *ctx = NULL;
    dr_plan_output out;
    dr_plan_options opts;
    dr_status s;
    uint32_t major, minor, patch;
    size_t i;
    int tick, rc = 0;

    printf("diffrefiner %s\n", dr_version(&major, &minor, &patch));
    weights = read_file(weights_path, &weights_len);
    if (!weights) {
        fprintf(stderr, "cannot read %s\n", weights_path);
        return 1;
    }
    for (i = 0; i < NUM_SCENES; i++) {
        char path[1024];
        snprintf(path, sizeof path, "%s/%s.bin", demo_dir, SCENES[i]);
        scene_bytes[i] = read_file(path, &scene_len[i]);
        if (!scene_bytes[i]) {
            fprintf(stderr, "cannot read %s\n", path);
            return 1;
        }
    }
    /* The memory this blob needs (int8 weights: a smaller workspace);
     * dr_context_size() would fit any blob. */
    s = dr_context_size_for(weights, weights_len, &size);
    if (s != DR_OK) {
        fprintf(stderr, "%s: %s\n", weights_path, dr_status_str(s));
        return 1;
    }
    /* C99 has no aligned_alloc: over-allocate and align by hand. */
    raw = malloc(size + align);
    if (!raw) return 1;
    mem = raw + (align - (size_t)((uintptr_t)raw % align)) % align;
    s = dr_init(mem, size, weights, weights_len, &ctx);
    if (s != DR_OK) {
        fprintf(stderr, "dr_init: %s\n", dr_status_str(s));
        return 1;
    }

    opts.ddim_steps = 1;
    /* The runtime safety filter: a candidate leaving the network's own
     * predicted road or running into its own detections is not followed
     * (flags DR_FLAG_SAFETY_RESELECTED; every candidate rejected: the braking
     * fallback with DR_FLAG_SAFETY_BRAKE, status DR_OK). */
    opts.safety_filter = DR_SAFETY_FILTER_ON;
    for (tick = 0; tick < TICKS; tick++) {
        size_t n = (size_t)tick % NUM_SCENES, raster_len;
        const uint8_t *raster;
        dr_ego_status ego;
        if (dr_scene_from_blob(scene_bytes[n], scene_len[n], &raster, &raster_len, &ego) != DR_OK) {
            fprintf(stderr, "bad scene %s\n", SCENES[n]);
            return 1;
        }
        /* The scene file carries the signal (signal_state, stop_distance_m);
         * a vehicle sets them from its map / signal pipeline each tick, and
         * DR_SIGNAL_UNKNOWN when there is no signal or the pipeline failed. */
        /* Every other second: two refinement steps. */
        opts.ddim_steps = (tick / TICK_HZ) % 2 ? 2 : 1;
        s = dr_plan(ctx, raster, raster_len, &ego, &opts, &out);
        if (s != DR_OK) rc = 1;
        print_plan(tick, SCENES[n], &out);
    }

    /* A truncated raster: the output is the braking fallback from the ego speed. */
    {
        const uint8_t *raster;
        size_t raster_len;
        dr_ego_status ego;
        dr_scene_from_blob(scene_bytes[0], scene_len[0], &raster, &raster_len, &ego);
        s = dr_plan(ctx, raster, raster_len - 1, &ego, &opts, &out);
        print_plan(TICKS, "straight/truncated", &out);
        if (s != DR_ERR_RASTER_LENGTH || !(out.flags & DR_FLAG_FALLBACK)) rc = 1;
    }

    /* A signal state outside DR_SIGNAL_* is refused like a bad command. */
    {
        const uint8_t *raster;
        size_t raster_len;
        dr_ego_status ego;
        dr_scene_from_blob(scene_bytes[0], scene_len[0], &raster, &raster_len, &ego);
        ego.signal_state = DR_SIGNAL_GREEN + 1;
        ego.stop_distance_m = 20.0f;
        s = dr_plan(ctx, raster, raster_len, &ego, &opts, &out);
        printf("bad signal state: status %d (%s) flags %" PRIu32 "\n", (int)s, dr_status_str(s),
               out.flags);
        if (s != DR_ERR_EGO_OUT_OF_RANGE || !(out.flags & DR_FLAG_FALLBACK)) rc = 1;
    }

    dr_release(ctx);
    free(raw);
    for (i = 0; i < NUM_SCENES; i++) free(scene_bytes[i]);
    free(weights);
    return rc;
}
