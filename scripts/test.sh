#!/usr/bin/env bash
# Runs every check of the project: the no_std builds of the core (also for
# the other embedded targets), clippy's panic-freedom lints on the core, the
# whole workspace's tests, the Cortex-M7 firmware under QEMU compared bit for
# bit with the host, and the core's tests on aarch64 under qemu-aarch64.
# Needs the rustup components that .ci/run installs (`bash .ci/install.sh`).
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== core builds for thumbv7em-none-eabihf (stable, prebuilt core)"
cargo build -p diffrefiner --release --target thumbv7em-none-eabihf

echo "== core builds with -Z build-std=core (no alloc, no std)"
cargo +nightly build -p diffrefiner --release -Z build-std=core --target thumbv7em-none-eabihf

echo "== core + ffi staticlib cross builds: thumbv7em, thumbv8m.main, riscv32imac, aarch64-unknown-none"
bash scripts/cross-build.sh

echo "== core, tests included, uses neither std nor alloc (comment lines excepted)"
if grep -rnE 'extern crate (std|alloc)|std::|alloc::|\bvec!|\bVec<' src/ \
  | grep -vE '^[^:]+:[0-9]+:[[:space:]]*//'; then
  echo "std/alloc in src/ (above): use fixed arrays and testutil's fill_* helpers" >&2
  exit 1
fi

echo "== clippy: no unwrap/expect/panic in the core"
cargo clippy -p diffrefiner --lib -- -D warnings -D clippy::unwrap_used -D clippy::expect_used -D clippy::panic
echo "== clippy: the core's unit tests are warning-free too"
cargo clippy -p diffrefiner --lib --tests -- -D warnings

echo "== formatting"
cargo fmt --all --check

echo "== clippy: the trainer uses deterministic float math only (clippy.toml)"
cargo clippy -p diffrefiner-train --all-targets -- -D clippy::disallowed_methods

# --- ffi ---
echo "== ffi: CMake example (cargo-built staticlib + C99 control loop)"
scripts/test-cmake.sh
# --- end ffi ---

echo "== workspace tests"
cargo test --workspace

echo "== firmware: Cortex-M7 under QEMU mps2-an500 (hashes, instructions, stack)"
(cd firmware/cortex-m7 && cargo fmt --check)
bash scripts/qemu-cortex-m7.sh > target/firmware-cortex-m7.txt
cat target/firmware-cortex-m7.txt

echo "== firmware hashes equal the host's, bit for bit"
DIFFREFINER_FIRMWARE_OUT="$PWD/target/firmware-cortex-m7.txt" \
  cargo test -p diffrefiner --test firmware_hash -- --include-ignored

echo "== firmware: panic sites kept in the image (none allowed beyond the count in docs/ROBUSTNESS.md on the plan path)"
bash scripts/panic-sites.sh --no-build --max-plan 0

echo "== aarch64: core tests under qemu-aarch64, int8 plan hashes vs the firmware"
bash scripts/test-aarch64.sh
DIFFREFINER_FIRMWARE_OUT="$PWD/target/firmware-cortex-m7.txt" \
  bash scripts/test-aarch64.sh --test firmware_hash -- --include-ignored

echo "== Miri: the core's unit tests that are fast enough when interpreted"
# The kernel tests over whole layers and the runtime's network tests take
# hours under Miri; these cover the unsafe slice reinterpretation (format),
# CRC, hashing, config, types, the backend and requantisation.
cargo +nightly miri test -p diffrefiner --lib -- config:: format:: hash:: types:: kernels::requant backend::

echo "== fuzz targets build and run briefly (docs/ROBUSTNESS.md has the long runs)"
for t in load plan ffi; do
  (cd fuzz && cargo +nightly fuzz run -O "$t" -- -max_total_time=30 -rss_limit_mb=4096)
done
