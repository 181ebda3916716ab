#!/usr/bin/env bash
# Runs every check of the project: the no_std builds of the core (also for
# the other embedded targets), clippy's panic-freedom lints on the core, the
# whole workspace's tests, the Cortex-M7 firmware under QEMU compared bit for
# bit with the host, the core's tests on aarch64 under qemu-aarch64, the C
# ABI's misuse run under valgrind, a Miri subset and short fuzz runs.
# Needs what `bash .ci/install.sh` installs. Ends with a table of the time
# each step took (docs/TESTING.md has the fresh-clone figures).
#
# Each crate is compiled as few times as the checks allow: the cross builds
# use the `ci-cross` profile (no fat LTO), the CMake example links the test
# profile's staticlib, the aarch64 suite runs once.
#
# Two lanes share the 2 cores: lane A (the host builds and tests, in order)
# runs in the foreground; lane B (aarch64 under qemu-aarch64, Miri, fuzz:
# mostly single-threaded emulation and interpretation, each in its own
# target directory so no cargo lock is shared) runs beside it at a lower
# priority, its log printed when it ends. The table gives each step's wall
# and CPU seconds (CPU > wall: it used both cores).
set -euo pipefail
cd "$(dirname "$0")/.."

# A fresh CI build gains nothing from incremental artefacts, nor from debug
# info (it costs compile and link time; a failing test's panic message
# names its file and line without it).
export CARGO_INCREMENTAL=0
export CARGO_PROFILE_DEV_DEBUG=0
export CARGO_PROFILE_TEST_DEBUG=0
LANE_B_DIR="$PWD/target/lane-b"

NAMES=()
SECS=()
CPUS=()
CURRENT=""
START=$SECONDS
TICK=$(getconf CLK_TCK)

# The lane's shell (set again by lane B): `cpu_now` runs in a command
# substitution, a subshell with its own counters.
LANE_PID=$BASHPID

# CPU seconds (user + system) of the lane shell's finished children so far.
cpu_now() {
  awk -v t="$TICK" '{ printf "%d", ($16 + $17) / t }' "/proc/$LANE_PID/stat"
}

# step NAME COMMAND...: runs one check, timed (wall and CPU).
step() {
  CURRENT="$1"
  shift
  echo "== $CURRENT"
  local t=$SECONDS c
  c=$(cpu_now)
  "$@"
  NAMES+=("$CURRENT")
  SECS+=($((SECONDS - t)))
  CPUS+=($(($(cpu_now) - c)))
  CURRENT=""
}

# kill_tree PID: stops a lane and everything it started.
kill_tree() {
  local c
  for c in $(awk -v p="$1" '$4 == p { print $1 }' /proc/[0-9]*/stat 2> /dev/null); do
    kill_tree "$c"
  done
  kill "$1" 2>/dev/null || true
}

report() {
  local rc=$?
  [ -z "${LANE_B_PID:-}" ] || kill_tree "$LANE_B_PID"
  echo
  echo "== step timings (s): wall, CPU, lane"
  local i n
  for i in "${!NAMES[@]}"; do
    printf '%6d %6d  A  %s\n' "${SECS[$i]}" "${CPUS[$i]}" "${NAMES[$i]}"
  done
  n=${#NAMES[@]}
  if [ -f "$LANE_B_DIR/steps.tsv" ]; then
    while IFS=$'\t' read -r w c name; do
      printf '%6d %6d  B  %s\n' "$w" "$c" "$name"
      n=$((n + 1))
    done < "$LANE_B_DIR/steps.tsv"
  fi
  [ -z "$CURRENT" ] || printf '%6s %6s     %s (FAILED)\n' "-" "-" "$CURRENT"
  printf '%6d %6s     total (wall)\n' $((SECONDS - START)) ""
  if [ "$rc" -eq 0 ]; then
    echo "steps: $n passed, 0 failed"
  else
    echo "steps: $n passed, 1 failed"
  fi
}
trap report EXIT

no_std_builds() {
  # thumbv7em-none-eabihf first (stable, prebuilt core), then the others.
  PROFILE=ci-cross bash scripts/cross-build.sh
  cargo +nightly build -q -p diffrefiner --profile ci-cross -Z build-std=core \
    --target thumbv7em-none-eabihf
}

unsafe_inventory() {
  # Every unsafe block is in docs/UNSAFE.md's table, per file.
  bash scripts/unsafe-inventory.sh
  # The kernel layer's rule (docs/ARCHITECTURE.md, "The kernel layer"):
  # reference kernels without SIMD, opt/<kernel>/{mod,<arch>}.rs, stages
  # without ISA choices.
  bash scripts/check-kernel-rule.sh
}

no_std_source() {
  if grep -rnE 'extern crate (std|alloc)|std::|alloc::|\bvec!|\bVec<' src/ \
    | grep -vE '^[^:]+:[0-9]+:[[:space:]]*//'; then
    echo "std/alloc in src/ (above): use fixed arrays and testutil's fill_* helpers" >&2
    return 1
  fi
}

lints() {
  cargo clippy -q -p diffrefiner --lib -- -D warnings \
    -D clippy::unwrap_used -D clippy::expect_used -D clippy::panic
  # The core's unit tests are warning-free too.
  cargo clippy -q -p diffrefiner --lib --tests -- -D warnings
  cargo fmt --all --check
  # The trainer uses deterministic float math only (clippy.toml).
  cargo clippy -q -p diffrefiner-train --all-targets -- -D clippy::disallowed_methods
  # rustdoc warning-free (the crate-level example runs as a doctest in the
  # workspace tests).
  RUSTDOCFLAGS="-D warnings" cargo doc -q --no-deps -p diffrefiner -p diffrefiner-capi -p diffrefiner-ffi \
    -p diffrefiner-train
}

isa_levels() {
  # Every level this host runs gives the pinned int8 hashes; the levels it
  # cannot run are named (stderr, shown here). Then the environment cap
  # end to end: the pinned-hash test at the portable level.
  cargo test -q -p diffrefiner --test int8 pinned_hashes_hold_at_every_isa_level -- --nocapture 2>&1 \
    | grep -E 'instruction set|WARNING|test result|panicked|FAILED'
  DIFFREFINER_ISA=portable cargo test -q -p diffrefiner --test int8 int8_output_hashes_are_pinned
  # A bad level is refused, naming it.
  if DIFFREFINER_ISA=fast target/debug/diffrefiner-train eval --count 1 >/dev/null 2>target/isa-refused.txt \
    || ! grep -q 'DIFFREFINER_ISA=fast: unknown' target/isa-refused.txt; then
    echo "DIFFREFINER_ISA=fast was not refused:" >&2
    cat target/isa-refused.txt >&2
    return 1
  fi
}

firmware() {
  (cd firmware/cortex-m7 && cargo fmt --check)
  bash scripts/qemu-cortex-m7.sh > target/firmware-cortex-m7.txt
  cat target/firmware-cortex-m7.txt
  # The firmware's hashes equal the host's, bit for bit.
  DIFFREFINER_FIRMWARE_OUT="$PWD/target/firmware-cortex-m7.txt" \
    cargo test -q -p diffrefiner --test firmware_hash -- --include-ignored
  # The same firmware on a Cortex-M33 (thumbv8m.main, DSP kernels) under
  # mps2-an505: the same hashes.
  bash scripts/qemu-cortex-m.sh --cpu cortex-m33 > target/firmware-cortex-m33.txt
  cat target/firmware-cortex-m33.txt
  DIFFREFINER_FIRMWARE_OUT="$PWD/target/firmware-cortex-m33.txt" \
    cargo test -q -p diffrefiner --test firmware_hash -- --include-ignored
  # Panic sites kept in the image: none allowed on the plan path
  # (docs/ROBUSTNESS.md).
  bash scripts/panic-sites.sh --no-build --max-plan 0
}

aarch64() {
  # Every core test, in lane B's own target directory, but two of
  # tests/int8.rs that repeat, under emulation, what is already shown here:
  # aarch64's levels (sdot, neon, portable) are each checked against the
  # textbook product by the kernels' unit tests, and the CPU's best end to
  # end by int8_output_hashes_are_pinned and the firmware hashes below
  # (scripts/aarch64-instructions.sh prints every level's hashes); and the
  # f32/f16/int8 agreement is a
  # property of the weights, computed on x86-64 (lane A) from outputs whose
  # bits aarch64 is shown to share (int8 pinned hashes, f32 reference test).
  # With them the int8 test binary took 520 s under qemu-aarch64 (the
  # fresh-clone run of b3f6cc9), most of lane B.
  # Third: tests/robustness.rs's hostile plan inputs (63 s alone under
  # qemu-aarch64, ~100 s beside lane A): random rasters and extreme ego
  # values through the validation and range guards, target-independent
  # logic over the integer and IEEE arithmetic whose bits aarch64 is shown
  # to share; the host runs it (lane A).
  # Then the error paths that need whole models or plans but compute
  # nothing target-specific (each 8-37 s under qemu-aarch64, ~100 s
  # together; the host runs them): the workspace-kind checks, the
  # weight-corruption and absurd-weight refusals, and the Cortex-M DSP
  # output stage emulated in portable code. And tests/slice.rs's plans
  # (about 50 under emulation): `plan` is `plan_begin` and a loop of
  # `plan_step`, so the pinned int8 hashes above already run the sliced
  # path on aarch64.
  local skip=(pinned_hashes_hold_at_every_isa_level
    int8_and_f16_agree_with_f32_on_the_reference_scenes
    hostile_plan_inputs_give_a_plan_in_range_or_an_error
    a_mismatched_workspace_is_an_error
    a_wrong_workspace_call_invalidates_the_workspace_too
    every_single_bit_flip_and_truncation_is_rejected_precisely
    absurd_weights_give_the_output_guard_error_not_a_plan
    the_dsp_stage_equals_the_portable_one
    sliced_int8_plans_equal_plan_on_reference_and_demo_scenes
    sliced_float_plans_equal_plan_on_reference_scenes
    step_count_does_not_depend_on_the_input) args=() n
  for n in "${skip[@]}"; do
    args+=(--skip "$n")
  done
  echo "aarch64: skipped (covered, see scripts/test.sh): ${skip[*]}"
  CARGO_TARGET_DIR="$LANE_B_DIR/cargo" bash scripts/test-aarch64.sh -- "${args[@]}"
  # QEMU's default CPU has the dot product extension (the `sdot` level);
  # as a Cortex-A53 (none) the core must choose `neon` and give the same
  # products: the kernels' tests and the detection test again there.
  CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L /usr/aarch64-linux-gnu -cpu cortex-a53" \
    CARGO_TARGET_DIR="$LANE_B_DIR/cargo" bash scripts/test-aarch64.sh --lib --test isa -- kernels::opt \
    detection_agrees_with_std
}

aarch64_firmware_hashes() {
  # The int8 plan hashes on aarch64 against the firmware's (the test binary
  # lane B built).
  DIFFREFINER_FIRMWARE_OUT="$PWD/target/firmware-cortex-m7.txt" CARGO_TARGET_DIR="$LANE_B_DIR/cargo" \
    bash scripts/test-aarch64.sh --test firmware_hash -- --include-ignored
}

miri() {
  # The kernel tests over whole layers and the runtime's network tests take
  # hours under Miri; these cover the unsafe slice reinterpretation (format),
  # CRC, hashing, config, types, the backend and requantisation.
  cargo +nightly miri test -q -p diffrefiner --lib -- \
    config:: format:: hash:: types:: kernels::requant backend::
}

fuzz() {
  # One build of the three targets, then the three short runs side by side.
  (cd fuzz && cargo +nightly fuzz build -O)
  local t pids=() failed=0
  for t in load plan ffi; do
    (cd fuzz && cargo +nightly fuzz run -O "$t" -- -max_total_time=10 -rss_limit_mb=4096 \
      > "$LANE_B_DIR/fuzz-$t.log" 2>&1) &
    pids+=($!)
  done
  for t in 0 1 2; do
    wait "${pids[$t]}" || failed=1
  done
  for t in load plan ffi; do
    echo "-- fuzz $t"
    tail -n 3 "$LANE_B_DIR/fuzz-$t.log"
  done
  if [ "$failed" -ne 0 ]; then
    cat "$LANE_B_DIR"/fuzz-*.log >&2
    return 1
  fi
}

# Lane B: a background shell with its own step records (steps.tsv).
lane_b() {
  set -euo pipefail
  # Below lane A: it fills the cores lane A leaves idle.
  LANE_PID=$BASHPID
  renice -n 10 -p "$LANE_PID" > /dev/null
  local name fn t c
  while IFS='|' read -r name fn; do
    echo "== [lane B] $name"
    t=$SECONDS
    c=$(cpu_now)
    "$fn"
    printf '%d\t%d\t%s\n' $((SECONDS - t)) $(($(cpu_now) - c)) "$name" >> "$LANE_B_DIR/steps.tsv"
  done <<'EOF'
aarch64: core tests under qemu-aarch64|aarch64
Miri: the core's fast unit tests|miri
fuzz targets build and run briefly, side by side (docs/ROBUSTNESS.md has the long runs)|fuzz
EOF
}

rm -rf "$LANE_B_DIR/steps.tsv" "$LANE_B_DIR"/fuzz-*.log "$LANE_B_DIR/lane.log"
mkdir -p "$LANE_B_DIR"
lane_b > "$LANE_B_DIR/lane.log" 2>&1 &
LANE_B_PID=$!

step "no_std builds: thumbv7em (stable and -Z build-std=core), thumbv8m.main, riscv32imac, aarch64-none; core + ffi staticlib" no_std_builds
step "core source uses neither std nor alloc" no_std_source
step "unsafe inventory (docs/UNSAFE.md) matches the source; the kernel layer's rule" unsafe_inventory
step "clippy (panic-freedom, warnings, deterministic float math), rustfmt, rustdoc" lints
step "workspace tests" cargo test --workspace
step "int8 hashes at every instruction-set level this host runs; DIFFREFINER_ISA honoured" isa_levels
step "ffi: CMake example (test-profile staticlib + C99 control loop)" env PROFILE=test scripts/test-cmake.sh
step "ffi: C misuse program under valgrind, documented stack needs (release staticlib)" scripts/test-ffi-misuse.sh
step "firmware: Cortex-M7 under QEMU mps2-an500 and Cortex-M33 under mps2-an505, hashes = host, panic sites" firmware

echo "== waiting for lane B (aarch64, Miri, fuzz)"
t=$SECONDS
lane_rc=0
wait "$LANE_B_PID" || lane_rc=$?
LANE_B_PID=""
cat "$LANE_B_DIR/lane.log"
echo "(lane A waited $((SECONDS - t)) s for lane B)"
if [ "$lane_rc" -ne 0 ]; then
  CURRENT="lane B (log above)"
  exit "$lane_rc"
fi
step "aarch64: int8 plan hashes vs the firmware" aarch64_firmware_hashes
