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
set -euo pipefail
cd "$(dirname "$0")/.."

NAMES=()
SECS=()
CURRENT=""
START=$SECONDS

# step NAME COMMAND...: runs one check, timed.
step() {
  CURRENT="$1"
  shift
  echo "== $CURRENT"
  local t=$SECONDS
  "$@"
  NAMES+=("$CURRENT")
  SECS+=($((SECONDS - t)))
  CURRENT=""
}

report() {
  local rc=$?
  echo
  echo "== step timings (s)"
  local i
  for i in "${!NAMES[@]}"; do
    printf '%6d  %s\n' "${SECS[$i]}" "${NAMES[$i]}"
  done
  [ -z "$CURRENT" ] || printf '%6s  %s (FAILED)\n' "-" "$CURRENT"
  printf '%6d  total\n' $((SECONDS - START))
  if [ "$rc" -eq 0 ]; then
    echo "steps: ${#NAMES[@]} passed, 0 failed"
  else
    echo "steps: ${#NAMES[@]} passed, 1 failed"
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
  RUSTDOCFLAGS="-D warnings" cargo doc -q --no-deps -p diffrefiner -p diffrefiner-ffi -p diffrefiner-train
}

firmware() {
  (cd firmware/cortex-m7 && cargo fmt --check)
  bash scripts/qemu-cortex-m7.sh > target/firmware-cortex-m7.txt
  cat target/firmware-cortex-m7.txt
  # The firmware's hashes equal the host's, bit for bit.
  DIFFREFINER_FIRMWARE_OUT="$PWD/target/firmware-cortex-m7.txt" \
    cargo test -q -p diffrefiner --test firmware_hash -- --include-ignored
  # Panic sites kept in the image: none allowed on the plan path
  # (docs/ROBUSTNESS.md).
  bash scripts/panic-sites.sh --no-build --max-plan 0
}

aarch64() {
  # Every core test, and the int8 plan hashes against the firmware's.
  DIFFREFINER_FIRMWARE_OUT="$PWD/target/firmware-cortex-m7.txt" bash scripts/test-aarch64.sh
  DIFFREFINER_FIRMWARE_OUT="$PWD/target/firmware-cortex-m7.txt" \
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
  local t
  for t in load plan ffi; do
    (cd fuzz && cargo +nightly fuzz run -O "$t" -- -max_total_time=30 -rss_limit_mb=4096)
  done
}

step "no_std builds: thumbv7em (stable and -Z build-std=core), thumbv8m.main, riscv32imac, aarch64-none; core + ffi staticlib" no_std_builds
step "core source uses neither std nor alloc" no_std_source
step "unsafe inventory (docs/UNSAFE.md) matches the source" unsafe_inventory
step "clippy (panic-freedom, warnings, deterministic float math), rustfmt, rustdoc" lints
step "workspace tests" cargo test --workspace
step "ffi: CMake example (test-profile staticlib + C99 control loop)" env PROFILE=test scripts/test-cmake.sh
step "ffi: C misuse program under valgrind, documented stack needs (release staticlib)" scripts/test-ffi-misuse.sh
step "firmware: Cortex-M7 under QEMU mps2-an500, hashes = host, panic sites" firmware
step "aarch64: core tests under qemu-aarch64, int8 plan hashes vs the firmware" aarch64
step "Miri: the core's fast unit tests" miri
step "fuzz targets build and run briefly (docs/ROBUSTNESS.md has the long runs)" fuzz
