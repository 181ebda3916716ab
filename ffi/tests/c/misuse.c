/*
 * The C ABI misused as a hostile integrator would (issue 17), every status
 * checked; run under valgrind by scripts/test-ffi-misuse.sh (any invalid
 * access or leak fails it). NULLs, bad lengths, misaligned pointers, a
 * context moved by memcpy (the old block freed), weights inside the
 * context memory, bad scene blobs (wrong raster dtype included), stage-order
 * misuse (a failed stage blocks the later ones), never-initialised,
 * released and poisoned contexts, the precedence of errors.
 *
 *   misuse WEIGHTS_DIR                  the misuse checks (int8 plans)
 *   misuse WEIGHTS_DIR --stack          each entry point on a thread with
 *                                       its documented stack (release
 *                                       build, this target: x86_64 or
 *                                       aarch64), and on half of it (must
 *                                       overflow), each in a child process
 *   misuse WEIGHTS_DIR --stack-measure  the smallest stack of each (1 KiB)
 *
 * scripts/test-ffi-misuse.sh runs it on x86_64 and, cross-linked, on
 * aarch64 under qemu-aarch64. C99 + POSIX (fork, pthread, mprotect for the
 * stack modes).
 */
#define _POSIX_C_SOURCE 200809L
#include "diffrefiner.h"

#include <limits.h>
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

static int failures = 0, checks = 0;

#define CHECK_EQ(got, want)                                                                    \
    do {                                                                                       \
        long long g_ = (long long)(got), w_ = (long long)(want);                               \
        checks++;                                                                              \
        if (g_ != w_) {                                                                        \
            failures++;                                                                        \
            fprintf(stderr, "%s:%d: %s = %lld (%s), want %lld (%s)\n", __FILE__, __LINE__, #got, \
                    g_, dr_status_str((dr_status)g_), w_, dr_status_str((dr_status)w_));       \
        }                                                                                      \
    } while (0)
#define CHECK(cond) CHECK_EQ(!!(cond), 1)

static uint8_t *read_file(const char *dir, const char *name, size_t *len) {
    char path[4096];
    FILE *f;
    long n;
    uint8_t *buf = NULL;
    snprintf(path, sizeof path, "%s/%s", dir, name);
    f = fopen(path, "rb");
    if (!f) {
        fprintf(stderr, "cannot read %s\n", path);
        exit(2);
    }
    if (fseek(f, 0, SEEK_END) == 0 && (n = ftell(f)) > 0 && fseek(f, 0, SEEK_SET) == 0) {
        buf = malloc((size_t)n);
        if (buf && fread(buf, 1, (size_t)n, f) != (size_t)n) {
            free(buf);
            buf = NULL;
        }
        *len = (size_t)n;
    }
    fclose(f);
    if (!buf) exit(2);
    return buf;
}

/* Zeroed, aligned context memory (zeroed: a never-initialised context is
 * read, and valgrind would rightly flag garbage). */
static void *ctx_mem(size_t len) {
    void *p = NULL;
    if (posix_memalign(&p, dr_context_align() < sizeof(void *) ? sizeof(void *) : dr_context_align(),
                       len) != 0)
        exit(2);
    memset(p, 0, len);
    return p;
}

static int is_fallback(const dr_plan_output *o, dr_status s) {
    return o->status == s && (o->flags & DR_FLAG_FALLBACK) && o->steps == 0 && o->selected == 0;
}

/* ------------------------------------------------------------ scene blobs */

static uint32_t crc32(const uint8_t *p, size_t n) {
    uint32_t c = 0xffffffffu;
    size_t i;
    int k;
    for (i = 0; i < n; i++) {
        c ^= p[i];
        for (k = 0; k < 8; k++) c = (c >> 1) ^ (0xedb88320u & (0u - (c & 1u)));
    }
    return ~c;
}

static size_t varint(uint8_t *o, uint32_t v) {
    size_t n = 0;
    while (v >= 0x80) {
        o[n++] = (uint8_t)(v | 0x80);
        v >>= 7;
    }
    o[n++] = (uint8_t)v;
    return n;
}

static void put32(uint8_t *o, uint32_t v) {
    int i;
    for (i = 0; i < 4; i++) o[i] = (uint8_t)(v >> (8 * i));
}

/* A scene blob (weight format: data, then the table) with a raster of
 * `rdtype` (0 F32, 1 F16, 2 I8, 3 I32) shape [2,128,128] and an F32 ego
 * [12]; the fingerprint is copied from `like` (a real blob). */
static uint8_t *scene_blob(const uint8_t *like, int rdtype, size_t *len) {
    static const size_t dsize[4] = {4, 2, 1, 4};
    const size_t rlen = 2 * 128 * 128 * dsize[rdtype], elen = 48;
    /* Data in table order (sorted by name): ego, then raster. */
    const size_t eoff = 64, roff = eoff + elen, toff = roff + rlen;
    uint8_t *b = calloc(toff + 128, 1);
    size_t t = toff;
    float ego[12] = {3, 0, 0, 0, 0, 1, 0, 0, 1, 0, 0, 20}; /* straight, red light 20 m ahead */
    if (!b) exit(2);
    memcpy(b + eoff, ego, sizeof ego); /* little-endian hosts */
    /* Entries sorted by name: "ego", "raster". */
    t += varint(b + t, 3), memcpy(b + t, "ego", 3), t += 3;
    b[t++] = 0, b[t++] = 1;
    t += varint(b + t, 12), t += varint(b + t, 0), t += varint(b + t, 0), t += varint(b + t, 0);
    t += varint(b + t, (uint32_t)eoff), t += varint(b + t, (uint32_t)elen);
    t += varint(b + t, 6), memcpy(b + t, "raster", 6), t += 6;
    b[t++] = (uint8_t)rdtype, b[t++] = 3;
    t += varint(b + t, 2), t += varint(b + t, 128), t += varint(b + t, 128), t += varint(b + t, 0);
    t += varint(b + t, (uint32_t)roff), t += varint(b + t, (uint32_t)rlen);
    memcpy(b, "DFRW", 4);
    b[4] = 1;                 /* version */
    memcpy(b + 8, like + 8, 8); /* fingerprint */
    put32(b + 16, (uint32_t)(t - 64));
    put32(b + 20, crc32(b + 64, t - 64));
    put32(b + 24, 2);
    put32(b + 28, (uint32_t)toff);
    put32(b + 32, (uint32_t)(t - toff));
    put32(b + 60, crc32(b, 60));
    *len = t;
    return b;
}

/* ------------------------------------------------------------ the misuse run */

static void misuse(const char *dir) {
    size_t wlen, flen, slen, need, i;
    uint8_t *w = read_file(dir, "diffrefiner-int8.bin", &wlen);
    uint8_t *wf = read_file(dir, "diffrefiner-f32.bin", &flen);
    uint8_t *sb = read_file(dir, "demo/straight.bin", &slen);
    const uint8_t *raster = NULL;
    size_t rlen = 0;
    dr_ego_status ego, bad_ego;
    dr_plan_options opts = {2, DR_SAFETY_FILTER_OFF}, bad_opts = {0, DR_SAFETY_FILTER_OFF};
    dr_plan_options bad_filter = {1, 2}, filtered = {1, DR_SAFETY_FILTER_ON};
    dr_plan_output out, ref, got;
    dr_context *ctx = NULL, *c2 = NULL;
    uint64_t store[sizeof(dr_plan_output) / 8 + 2];
    dr_plan_output *odd = (dr_plan_output *)((uint8_t *)store + 1);
    void *mem, *mem2;
    uint32_t ma, mi, pa;
    dr_status s;

    /* Version, status strings, sizes. */
    CHECK(dr_version(NULL, NULL, NULL) != NULL);
    CHECK(dr_version(&ma, &mi, &pa) != NULL);
    for (s = -2; s < 40; s++) CHECK(dr_status_str(s) != NULL);
    CHECK(strcmp(dr_status_str(DR_ERR_BUSY), dr_status_str(999)) != 0);
    CHECK(strcmp(dr_status_str(DR_ERR_OVERLAP), dr_status_str(999)) != 0);
    CHECK_EQ(dr_context_size_for(NULL, wlen, &need), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_context_size_for(w, wlen, NULL), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_context_size_for(w, wlen, (size_t *)((uint8_t *)store + 1)), DR_ERR_MISALIGNED);
    CHECK_EQ(dr_context_size_for(w, SIZE_MAX, &need), DR_ERR_WEIGHTS_INVALID);
    CHECK_EQ(dr_context_size_for(w, (size_t)PTRDIFF_MAX + 1, &need), DR_ERR_WEIGHTS_INVALID);
    CHECK_EQ(dr_context_size_for(w, wlen - 1, NULL), DR_ERR_WEIGHTS_INVALID); /* blob before size */
    CHECK_EQ(dr_context_size_for(w, wlen, &need), DR_OK);
    CHECK(need <= dr_context_size());

    /* Scenes. */
    CHECK_EQ(dr_scene_from_blob(sb, slen, &raster, &rlen, &ego), DR_OK);
    CHECK_EQ(rlen, DR_RASTER_LEN);
    CHECK_EQ(dr_scene_from_blob(NULL, slen, &raster, &rlen, &ego), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_scene_from_blob(sb, slen, NULL, &rlen, &ego), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_scene_from_blob(sb, slen, &raster, NULL, &ego), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_scene_from_blob(sb, slen, &raster, &rlen, NULL), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_scene_from_blob(sb, slen, &raster, &rlen, (dr_ego_status *)((uint8_t *)store + 1)),
             DR_ERR_MISALIGNED);
    CHECK_EQ(dr_scene_from_blob(sb, slen - 1, NULL, NULL, NULL), DR_ERR_SCENE_INVALID);
    CHECK_EQ(dr_scene_from_blob(sb, SIZE_MAX, &raster, &rlen, &ego), DR_ERR_SCENE_INVALID);
    CHECK_EQ(dr_scene_from_blob(w, wlen, &raster, &rlen, &ego), DR_ERR_SCENE_INVALID);
    {
        int dt;
        for (dt = 0; dt < 4; dt++) {
            size_t blen;
            const uint8_t *r = NULL;
            size_t rl = 0;
            dr_ego_status e;
            uint8_t *b = scene_blob(sb, dt, &blen);
            CHECK_EQ(dr_scene_from_blob(b, blen, &r, &rl, &e), dt == 2 ? DR_OK : DR_ERR_SCENE_INVALID);
            if (dt == 2) CHECK_EQ(rl, DR_RASTER_LEN);
            free(b);
        }
    }
    CHECK_EQ(dr_scene_from_blob(sb, slen, &raster, &rlen, &ego), DR_OK);
    bad_ego = ego;
    bad_ego.velocity[1] = 0.0f / 0.0f;

    /* dr_init: NULLs, sizes, alignment, weights. */
    mem = ctx_mem(dr_context_size());
    CHECK_EQ(dr_init(mem, dr_context_size(), w, wlen, NULL), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_init(NULL, dr_context_size(), w, wlen, &ctx), DR_ERR_NULL_POINTER);
    CHECK(ctx == NULL);
    CHECK_EQ(dr_init(mem, dr_context_size(), NULL, wlen, &ctx), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_init(mem, 8, w, wlen, &ctx), DR_ERR_MEMORY_TOO_SMALL);
    CHECK_EQ(dr_init(mem, need - 1, w, wlen, &ctx), DR_ERR_MEMORY_TOO_SMALL);
    CHECK_EQ(dr_init((uint8_t *)mem + 1, need, w, wlen, &ctx), DR_ERR_MISALIGNED);
    CHECK_EQ(dr_init(mem, need, w, wlen - 1, &ctx), DR_ERR_WEIGHTS_INVALID);
    CHECK_EQ(dr_init(mem, need, w, SIZE_MAX, &ctx), DR_ERR_WEIGHTS_INVALID);
    CHECK_EQ(dr_init(mem, need, w, wlen - 1, NULL), DR_ERR_WEIGHTS_INVALID); /* weights before out */
    CHECK_EQ(dr_init(mem, need, w, wlen, (dr_context **)((uint8_t *)store + 1)), DR_ERR_MISALIGNED);
    /* The poisoned memory is refused by every call. */
    CHECK_EQ(dr_plan((dr_context *)mem, raster, rlen, &ego, NULL, &out), DR_ERR_INIT_FAILED);
    CHECK(is_fallback(&out, DR_ERR_INIT_FAILED));
    CHECK_EQ(dr_proposal((dr_context *)mem), DR_ERR_INIT_FAILED);
    CHECK_EQ(dr_release(NULL), DR_OK);

    /* Never initialised. */
    mem2 = ctx_mem(dr_context_size());
    CHECK_EQ(dr_plan((dr_context *)mem2, raster, rlen, &ego, NULL, &out), DR_ERR_NOT_INITIALISED);
    CHECK(is_fallback(&out, DR_ERR_NOT_INITIALISED));
    CHECK_EQ(dr_refine((dr_context *)mem2, NULL, &out), DR_ERR_NOT_INITIALISED);
    free(mem2);

    /* A good context, and its plans' misuse. */
    CHECK_EQ(dr_init(mem, need, w, wlen, &ctx), DR_OK);
    CHECK_EQ(dr_plan(ctx, raster, rlen, &ego, &opts, &ref), DR_OK);
    CHECK_EQ(dr_plan(NULL, raster, rlen, &ego, NULL, &out), DR_ERR_NULL_POINTER);
    CHECK(is_fallback(&out, DR_ERR_NULL_POINTER));
    CHECK_EQ(dr_plan((dr_context *)((uint8_t *)ctx + 4), raster, rlen, &ego, NULL, &out),
             DR_ERR_MISALIGNED);
    CHECK_EQ(dr_plan(ctx, NULL, rlen, &ego, NULL, &out), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_plan(ctx, raster, 0, &ego, NULL, &out), DR_ERR_RASTER_LENGTH);
    CHECK_EQ(dr_plan(ctx, raster, 100, &ego, NULL, &out), DR_ERR_RASTER_LENGTH);
    CHECK_EQ(dr_plan(ctx, raster, rlen + 1, &ego, NULL, &out), DR_ERR_RASTER_LENGTH);
    CHECK_EQ(dr_plan(ctx, raster, SIZE_MAX, &ego, NULL, &out), DR_ERR_RASTER_LENGTH);
    CHECK(is_fallback(&out, DR_ERR_RASTER_LENGTH));
    CHECK_EQ(dr_plan(ctx, raster, rlen, NULL, NULL, &out), DR_ERR_NULL_POINTER);
    CHECK(out.flags & DR_FLAG_SPEED_ASSUMED);
    CHECK_EQ(dr_plan(ctx, raster, rlen, (const dr_ego_status *)((uint8_t *)store + 1), NULL, &out),
             DR_ERR_MISALIGNED);
    CHECK_EQ(dr_plan(ctx, raster, rlen, &bad_ego, NULL, &out), DR_ERR_EGO_NON_FINITE);
    {
        /* The signal: a state outside DR_SIGNAL_* or a known state with a
         * NaN / far stop distance is refused; an unknown one's distance is
         * ignored. */
        dr_ego_status e = ego;
        e.signal_state = 4;
        CHECK_EQ(dr_plan(ctx, raster, rlen, &e, NULL, &out), DR_ERR_EGO_OUT_OF_RANGE);
        CHECK(is_fallback(&out, DR_ERR_EGO_OUT_OF_RANGE));
        e.signal_state = DR_SIGNAL_RED;
        e.stop_distance_m = 0.0f / 0.0f;
        CHECK_EQ(dr_plan(ctx, raster, rlen, &e, NULL, &out), DR_ERR_EGO_NON_FINITE);
        e.stop_distance_m = 1001.0f;
        CHECK_EQ(dr_plan(ctx, raster, rlen, &e, NULL, &out), DR_ERR_EGO_OUT_OF_RANGE);
        e.signal_state = DR_SIGNAL_UNKNOWN;
        e.stop_distance_m = 0.0f / 0.0f;
        CHECK_EQ(dr_plan(ctx, raster, rlen, &e, NULL, &out), DR_OK);
    }
    CHECK_EQ(dr_plan(ctx, raster, rlen, &ego, &bad_opts, &out), DR_ERR_STEPS);
    /* The safety filter option: neither off nor on is refused; on, a plan. */
    CHECK_EQ(dr_plan(ctx, raster, rlen, &ego, &bad_filter, &out), DR_ERR_SAFETY_FILTER);
    CHECK_EQ(dr_refine(ctx, &bad_filter, &out), DR_ERR_SAFETY_FILTER);
    CHECK_EQ(dr_plan(ctx, raster, rlen, &ego, &filtered, &out), DR_OK);
    CHECK_EQ(dr_plan(ctx, raster, rlen, &ego, (const dr_plan_options *)((uint8_t *)store + 1), &out),
             DR_ERR_MISALIGNED);
    CHECK_EQ(dr_plan(ctx, raster, rlen, &ego, NULL, NULL), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_plan(ctx, raster, rlen, &ego, NULL, odd), DR_ERR_MISALIGNED);
    /* Precedence: the input's error, not the out's (issue 17.11). */
    CHECK_EQ(dr_plan(ctx, raster, 100, &ego, NULL, odd), DR_ERR_RASTER_LENGTH);
    CHECK_EQ(dr_plan(ctx, raster, rlen, &bad_ego, NULL, NULL), DR_ERR_EGO_NON_FINITE);
    CHECK_EQ(dr_refine(ctx, &bad_opts, odd), DR_ERR_STEPS);
    /* A raster or output inside the context memory. */
    CHECK_EQ(dr_plan(ctx, (const uint8_t *)mem + need - DR_RASTER_LEN, DR_RASTER_LEN, &ego, NULL, &out),
             DR_ERR_OVERLAP);
    CHECK_EQ(dr_plan(ctx, raster, rlen, &ego, NULL, (dr_plan_output *)((uint8_t *)mem + 4096)),
             DR_ERR_OVERLAP);

    /* Stage order, and a failed stage blocks the later ones (issue 17.1). */
    CHECK_EQ(dr_proposal(NULL), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_refine(NULL, NULL, &out), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_perception(ctx, raster, rlen, &ego), DR_OK);
    CHECK_EQ(dr_proposal(ctx), DR_OK);
    CHECK_EQ(dr_refine(ctx, &opts, &got), DR_OK);
    CHECK(memcmp(&got, &ref, sizeof got) == 0);
    CHECK_EQ(dr_perception(ctx, raster, rlen, &bad_ego), DR_ERR_EGO_NON_FINITE);
    CHECK_EQ(dr_proposal(ctx), DR_ERR_STAGE_ORDER);
    CHECK_EQ(dr_refine(ctx, &opts, &out), DR_ERR_STAGE_ORDER);
    CHECK(is_fallback(&out, DR_ERR_STAGE_ORDER));
    CHECK_EQ(dr_plan(ctx, raster, rlen, &ego, &opts, &out), DR_OK);
    CHECK_EQ(dr_plan(ctx, raster, 100, &ego, &opts, &out), DR_ERR_RASTER_LENGTH);
    CHECK_EQ(dr_refine(ctx, &opts, &out), DR_ERR_STAGE_ORDER);
    CHECK(is_fallback(&out, DR_ERR_STAGE_ORDER));

    /* The time-sliced plan (issue 19.5): dr_plan's output bit for bit;
     * misuse is DR_ERR_PLAN_STATE with the fallback. */
    CHECK_EQ(dr_plan_step(NULL, &out), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_plan_step(ctx, &out), DR_ERR_PLAN_STATE);
    CHECK(is_fallback(&out, DR_ERR_PLAN_STATE));
    CHECK_EQ(dr_plan_begin(NULL, raster, rlen, &ego, &opts), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_plan_begin(ctx, raster, 100, &ego, &opts), DR_ERR_RASTER_LENGTH);
    CHECK_EQ(dr_plan_begin(ctx, raster, rlen, &bad_ego, &opts), DR_ERR_EGO_NON_FINITE);
    CHECK_EQ(dr_plan_begin(ctx, raster, rlen, &ego, &bad_filter), DR_ERR_SAFETY_FILTER);
    CHECK_EQ(dr_plan_step(ctx, &out), DR_ERR_PLAN_STATE);
    CHECK_EQ(dr_plan_begin(ctx, raster, rlen, &ego, &opts), DR_OK);
    CHECK_EQ(dr_plan_step(ctx, NULL), DR_ERR_NULL_POINTER);
    CHECK_EQ(dr_plan_step(ctx, &out), DR_ERR_PLAN_STATE);
    CHECK_EQ(dr_plan_begin(ctx, raster, rlen, &ego, &opts), DR_OK);
    CHECK_EQ(dr_plan_step(ctx, &out), DR_PLAN_PENDING);
    CHECK_EQ(dr_perception(ctx, raster, rlen, &ego), DR_OK);
    CHECK_EQ(dr_plan_step(ctx, &out), DR_ERR_PLAN_STATE);
    {
        dr_status s;
        int steps = 0;
        CHECK_EQ(dr_plan_begin(ctx, raster, rlen, &ego, &opts), DR_OK);
        do {
            s = dr_plan_step(ctx, &got);
            steps++;
        } while (s == DR_PLAN_PENDING && steps < 1000);
        CHECK_EQ(s, DR_OK);
        CHECK(memcmp(&got, &ref, sizeof got) == 0);
        CHECK_EQ(dr_plan_step(ctx, &out), DR_ERR_PLAN_STATE);
        CHECK(is_fallback(&out, DR_ERR_PLAN_STATE));
    }

    /* A context moved by memcpy; the old block freed (issue 17.3). */
    CHECK_EQ(dr_perception(ctx, raster, rlen, &ego), DR_OK);
    mem2 = ctx_mem(need);
    memcpy(mem2, mem, need);
    free(mem);
    mem = NULL;
    c2 = (dr_context *)mem2;
    CHECK_EQ(dr_proposal(c2), DR_OK);
    CHECK_EQ(dr_refine(c2, &opts, &got), DR_OK);
    CHECK(memcmp(&got, &ref, sizeof got) == 0);
    CHECK_EQ(dr_plan(c2, raster, rlen, &ego, &opts, &got), DR_OK);
    CHECK(memcmp(&got, &ref, sizeof got) == 0);

    /* Weights inside the context memory (issue 17.4): refused, intact. */
    {
        size_t blen = dr_context_size() + 2 * wlen;
        uint8_t *block = ctx_mem(blen);
        size_t at[3];
        at[0] = 64;                             /* inside */
        at[1] = dr_context_size() - wlen / 2;   /* straddling the end */
        at[2] = dr_context_size() - 1;          /* one byte shared */
        for (i = 0; i < 3; i++) {
            dr_context *c = (dr_context *)1;
            memcpy(block + at[i], w, wlen);
            CHECK_EQ(dr_init(block, dr_context_size(), block + at[i], wlen, &c), DR_ERR_OVERLAP);
            CHECK(c == NULL);
            CHECK(memcmp(block + at[i], w, wlen) == 0);
        }
        memcpy(block + dr_context_size(), w, wlen);
        CHECK_EQ(dr_init(block, dr_context_size(), block + dr_context_size(), wlen, &ctx), DR_OK);
        CHECK_EQ(dr_plan(ctx, raster, rlen, &ego, &opts, &got), DR_OK);
        CHECK(memcmp(&got, &ref, sizeof got) == 0);
        CHECK_EQ(dr_release(ctx), DR_OK);
        free(block);
    }

    /* Re-initialising a moved context with the float blob (larger need). */
    CHECK_EQ(dr_init(mem2, need, wf, flen, &ctx), DR_ERR_MEMORY_TOO_SMALL);
    CHECK_EQ(dr_plan(c2, raster, rlen, &ego, NULL, &out), DR_ERR_INIT_FAILED);
    CHECK_EQ(dr_init(mem2, need, w, wlen, &ctx), DR_OK);
    CHECK_EQ(dr_release(ctx), DR_OK);
    CHECK_EQ(dr_plan(ctx, raster, rlen, &ego, NULL, &out), DR_ERR_NOT_INITIALISED);
    CHECK_EQ(dr_release(ctx), DR_OK);
    free(mem2);
    free(w);
    free(wf);
    free(sb);
}

/* ------------------------------------------------------------ stack */

struct stack_case {
    const char *name;
    const char *weights; /* file under WEIGHTS_DIR */
    size_t documented;   /* bytes (the thread stack size), release, this target */
};

/* The release figures of include/diffrefiner.h for the target this is
 * built for, in KiB: STACK(x86_64, aarch64). Figures below STACK_FLOOR
 * (16 KiB, x86_64's PTHREAD_STACK_MIN) are given as 16 KiB. */
#if defined(__x86_64__)
#define STACK(x86_64, aarch64) ((size_t)(x86_64) * 1024)
#elif defined(__aarch64__)
#define STACK(x86_64, aarch64) ((size_t)(aarch64) * 1024)
#else
#define STACK(x86_64, aarch64) ((size_t)0) /* no figures: --stack fails */
#define NO_STACK_FIGURES
#endif
#define STACK_FLOOR ((size_t)16 * 1024)
/* --stack-measure searches down to here (emulated below PTHREAD_STACK_MIN). */
#define MEASURE_FLOOR ((size_t)4 * 1024)

static const struct stack_case CASES[] = {
    {"init", "diffrefiner-f32.bin", STACK(60, 64)},
    {"init", "diffrefiner-int8.bin", STACK(60, 64)},
    {"size_for", "diffrefiner-f32.bin", STACK(60, 64)},
    {"size_for", "diffrefiner-int8.bin", STACK(60, 64)},
    {"plan", "diffrefiner-f32.bin", STACK(20, 24)},
    {"plan", "diffrefiner-int8.bin", STACK(40, 32)},
    {"perception", "diffrefiner-f32.bin", STACK(16, 16)},
    {"perception", "diffrefiner-int8.bin", STACK(32, 28)},
    {"proposal", "diffrefiner-f32.bin", STACK(16, 16)},
    {"proposal", "diffrefiner-int8.bin", STACK(28, 20)},
    {"refine", "diffrefiner-f32.bin", STACK(20, 24)},
    {"refine", "diffrefiner-int8.bin", STACK(40, 28)},
    {"plan_begin", "diffrefiner-f32.bin", STACK(16, 16)},
    {"plan_begin", "diffrefiner-int8.bin", STACK(16, 16)},
    /* every dr_plan_step of a 5-step plan, the peak of them */
    {"plan_step", "diffrefiner-f32.bin", STACK(20, 24)},
    {"plan_step", "diffrefiner-int8.bin", STACK(40, 32)},
    {"scene", "demo/curve.bin", STACK(16, 16)},
    /* dr_version, dr_status_str, dr_context_size, dr_context_align, dr_release */
    {"others", "diffrefiner-int8.bin", STACK(16, 16)},
};
#define NUM_CASES (sizeof CASES / sizeof CASES[0])

struct job {
    const char *name;
    const uint8_t *w, *raster;
    size_t wlen;
    void *mem;
    dr_context *ctx;
    dr_ego_status ego;
    dr_status status;
    size_t pad; /* bytes to reserve first (emulated small stacks) */
};

static void *run_job(void *p) {
    struct job *j = p;
    dr_plan_options opts = {5, DR_SAFETY_FILTER_OFF};
    dr_plan_output out;
    size_t n;
    const uint8_t *r;
    dr_ego_status e;
    uint32_t v[3];
    if (!strcmp(j->name, "init")) {
        dr_context *c;
        j->status = dr_init(j->mem, dr_context_size(), j->w, j->wlen, &c);
    } else if (!strcmp(j->name, "size_for")) {
        j->status = dr_context_size_for(j->w, j->wlen, &n);
    } else if (!strcmp(j->name, "plan")) {
        j->status = dr_plan(j->ctx, j->raster, DR_RASTER_LEN, &j->ego, &opts, &out);
    } else if (!strcmp(j->name, "perception")) {
        j->status = dr_perception(j->ctx, j->raster, DR_RASTER_LEN, &j->ego);
    } else if (!strcmp(j->name, "proposal")) {
        j->status = dr_proposal(j->ctx);
    } else if (!strcmp(j->name, "refine")) {
        j->status = dr_refine(j->ctx, &opts, &out);
    } else if (!strcmp(j->name, "plan_begin")) {
        j->status = dr_plan_begin(j->ctx, j->raster, DR_RASTER_LEN, &j->ego, &opts);
    } else if (!strcmp(j->name, "plan_step")) {
        do {
            j->status = dr_plan_step(j->ctx, &out);
        } while (j->status == DR_PLAN_PENDING);
    } else if (!strcmp(j->name, "others")) {
        int ok = dr_version(&v[0], &v[1], &v[2]) != NULL && dr_context_size() > 0 &&
                 dr_context_align() > 0 && dr_status_str(DR_ERR_BUSY) != NULL;
        j->status = ok ? dr_release(j->ctx) : DR_ERR_INTERNAL;
    } else {
        j->status = dr_scene_from_blob(j->w, j->wlen, &r, &n, &e);
    }
    return NULL;
}

/* Keeps the reservation of `reserve_then_run` alive (the compiler may not
 * drop a VLA whose address escapes), and calls the job through a pointer
 * it cannot see through, so the job's frame is never merged into (and
 * allocated above) the reservation. */
static char *volatile pad_sink;
static void *(*volatile job_fn)(void *) = run_job;

/* The start routine of an emulated small stack: reserves `pad` bytes (a
 * VLA, so the stack pointer moves down by them), then runs the job below. */
static void *reserve_then_run(void *p) {
    struct job *j = p;
    char pad[j->pad > 0 ? j->pad : 1];
    pad_sink = pad;
    job_fn(j);
    pad_sink = NULL;
    return NULL;
}

/* Guard below an emulated stack: larger than any frame, so an overflow
 * cannot jump over it. */
#define GUARD ((size_t)64 * 1024)

/* Starts `j` on a thread of `bytes` of stack and joins it. Sizes of at
 * least PTHREAD_STACK_MIN (16 KiB on x86_64) are a thread of exactly that
 * stack size. Smaller ones (glibc on aarch64 refuses any below its
 * PTHREAD_STACK_MIN, 128 KiB) are emulated: the thread runs on our own
 * memory (pthread_attr_setstack) of PTHREAD_STACK_MIN bytes above a GUARD
 * of PROT_NONE pages; glibc puts the thread descriptor and static TLS
 * at its top as on a stack it allocates, and the start routine first
 * reserves all but `bytes` of it (counted from the top), so the call finds
 * as much stack as on a thread of `bytes`, and an overflow hits the guard.
 * 0 on success. */
static int run_on_thread(struct job *j, size_t bytes) {
    pthread_attr_t attr;
    pthread_t t;
    void *(*start)(void *) = run_job;
    if (pthread_attr_init(&attr)) return 1;
    if (bytes >= (size_t)PTHREAD_STACK_MIN) {
        if (pthread_attr_setstacksize(&attr, bytes)) return 1;
    } else {
        size_t page = (size_t)sysconf(_SC_PAGESIZE);
        size_t size = (size_t)PTHREAD_STACK_MIN;
        void *mem = NULL;
        if (GUARD % page || size % page || posix_memalign(&mem, page, GUARD + size)) return 1;
        if (mprotect(mem, GUARD, PROT_NONE)) return 1;
        /* usable from the top: size; wanted: bytes */
        j->pad = size - bytes;
        if (pthread_attr_setstack(&attr, (char *)mem + GUARD, size)) return 1;
        start = reserve_then_run;
    }
    return pthread_create(&t, &attr, start, j) || pthread_join(t, NULL);
}

/* Runs case `c` on a thread of `bytes` of stack in a child process: 1 if the
 * call returned DR_OK, 0 if it failed or the child died (overflow). */
static int runs_on(const char *dir, const struct stack_case *c, size_t bytes) {
    pid_t pid;
    int st;
    fflush(NULL);
    pid = fork();
    if (pid < 0) exit(2);
    if (pid == 0) {
        struct rlimit no_core = {0, 0};
        struct job j;
        size_t slen;
        uint8_t *sb = read_file(dir, "demo/left_turn.bin", &slen);
        const uint8_t *raster;
        size_t rlen;
        setrlimit(RLIMIT_CORE, &no_core); /* an overflow is expected: no core file */
        memset(&j, 0, sizeof j);
        j.name = c->name;
        j.w = read_file(dir, c->weights, &j.wlen);
        if (dr_scene_from_blob(sb, slen, &raster, &rlen, &j.ego) != DR_OK) _exit(3);
        j.raster = raster;
        j.mem = ctx_mem(dr_context_size());
        if (strcmp(c->name, "init") && strcmp(c->name, "size_for") && strcmp(c->name, "scene")) {
            if (dr_init(j.mem, dr_context_size(), j.w, j.wlen, &j.ctx) != DR_OK) _exit(3);
            if (!strcmp(c->name, "proposal") || !strcmp(c->name, "refine"))
                if (dr_perception(j.ctx, raster, rlen, &j.ego) != DR_OK) _exit(3);
            if (!strcmp(c->name, "refine") && dr_proposal(j.ctx) != DR_OK) _exit(3);
            if (!strcmp(c->name, "plan_step")) {
                dr_plan_options o = {5, DR_SAFETY_FILTER_OFF};
                if (dr_plan_begin(j.ctx, raster, rlen, &j.ego, &o) != DR_OK) _exit(3);
            }
        }
        if (run_on_thread(&j, bytes)) _exit(4);
        _exit(j.status == DR_OK ? 0 : 5);
    }
    if (waitpid(pid, &st, 0) != pid) exit(2);
    return WIFEXITED(st) && WEXITSTATUS(st) == 0;
}

static size_t need_of(const struct stack_case *c) {
    return c->documented > STACK_FLOOR ? c->documented : STACK_FLOOR;
}

static int stack_check(const char *dir) {
    size_t i;
    int bad = 0;
#ifdef NO_STACK_FIGURES
    fprintf(stderr, "stack: no documented figures for this target\n");
    return 1;
#endif
    for (i = 0; i < NUM_CASES; i++) {
        const struct stack_case *c = &CASES[i];
        size_t need = need_of(c), less = need / 2;
        int ok = runs_on(dir, c, need);
        int teeth = need < 32 * 1024 || !runs_on(dir, c, less);
        printf("stack %-10s %-22s %7zu B: %s%s\n", c->name, c->weights, need, ok ? "ok" : "OVERFLOW",
               teeth ? "" : " (and on half of it: the check has no teeth)");
        bad |= !ok || !teeth;
    }
    return bad;
}

static void stack_measure(const char *dir) {
    size_t i;
    for (i = 0; i < NUM_CASES; i++) {
        size_t lo = MEASURE_FLOOR / 1024, hi = 512;
        if (runs_on(dir, &CASES[i], lo * 1024)) {
            printf("stack %-10s %-22s <= %zu B\n", CASES[i].name, CASES[i].weights, lo * 1024);
            continue;
        }
        while (hi - lo > 1) {
            size_t mid = (lo + hi) / 2;
            if (runs_on(dir, &CASES[i], mid * 1024))
                hi = mid;
            else
                lo = mid;
        }
        printf("stack %-10s %-22s %zu B\n", CASES[i].name, CASES[i].weights, hi * 1024);
    }
}

int main(int argc, char **argv) {
    if (argc < 2) {
        fprintf(stderr, "usage: misuse WEIGHTS_DIR [--stack | --stack-measure]\n");
        return 2;
    }
    if (argc > 2 && !strcmp(argv[2], "--stack")) return stack_check(argv[1]);
    if (argc > 2 && !strcmp(argv[2], "--stack-measure")) {
        stack_measure(argv[1]);
        return 0;
    }
    misuse(argv[1]);
    printf("misuse: %d checks, %d failed\n", checks, failures);
    return failures != 0;
}
