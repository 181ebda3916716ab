#!/usr/bin/env bash
# Installs what a fresh machine lacks for the test suite. Idempotent.
set -euo pipefail
command -v rustup >/dev/null || { echo "rustup is required" >&2; exit 1; }
# cargo-fuzz (issue 7: the fuzz targets' build and short runs) compiles from
# source: started first, beside the downloads below (network-bound), and
# as a debug build (a thin command-line driver; a third of the release
# build's CPU time).
fuzz_pid=""
if ! command -v cargo-fuzz >/dev/null; then
  cargo install -q cargo-fuzz --version 0.13.2 --locked --debug &
  fuzz_pid=$!
fi
rustup toolchain list | grep -q '^nightly' || rustup toolchain install nightly --profile minimal
rustup target add thumbv7em-none-eabihf
rustup +nightly component add rust-src
rustup component add clippy rustfmt
# Embedded and cross targets (scripts/cross-build.sh, scripts/test-aarch64.sh).
rustup target add thumbv8m.main-none-eabihf riscv32imac-unknown-none-elf aarch64-unknown-none aarch64-unknown-linux-gnu
# llvm-size of the firmware image (docs/EMBEDDED.md).
rustup component add llvm-tools
# QEMU for the Cortex-M7 firmware and aarch64 user mode, and the aarch64 linker.
need=()
command -v qemu-system-arm >/dev/null || need+=(qemu-system-arm)
command -v qemu-aarch64 >/dev/null || need+=(qemu-user)
command -v aarch64-linux-gnu-gcc >/dev/null || need+=(gcc-aarch64-linux-gnu libc6-dev-arm64-cross)
# The C ABI's misuse run under a memory checker (scripts/test-ffi-misuse.sh).
command -v valgrind >/dev/null || need+=(valgrind)
if [ "${#need[@]}" -gt 0 ]; then
  sudo=()
  [ "$(id -u)" -eq 0 ] || sudo=(sudo)
  "${sudo[@]}" apt-get update
  "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends "${need[@]}"
fi

# Robustness (issue 7): Miri runs a subset of the core's unit tests (nightly).
rustup +nightly component add miri

# --- ffi (C/C++ examples, CMake example): compilers and cmake ---
if ! command -v cmake >/dev/null || ! command -v gcc >/dev/null || ! command -v g++ >/dev/null; then
  sudo=()
  [ "$(id -u)" -eq 0 ] || sudo=(sudo)
  "${sudo[@]}" apt-get update -qq
  "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends cmake gcc g++
fi
# --- end ffi ---

# cargo-fuzz (started at the top).
[ -z "$fuzz_pid" ] || wait "$fuzz_pid"
