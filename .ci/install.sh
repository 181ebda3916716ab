#!/usr/bin/env bash
# Installs what a fresh machine lacks for the test suite. Idempotent.
set -euo pipefail
command -v rustup >/dev/null || { echo "rustup is required" >&2; exit 1; }
rustup toolchain list | grep -q '^nightly' || rustup toolchain install nightly --profile minimal
rustup target add thumbv7em-none-eabihf
rustup +nightly component add rust-src
rustup component add clippy rustfmt

# --- ffi (C/C++ examples, CMake example): compilers and cmake ---
if ! command -v cmake >/dev/null || ! command -v gcc >/dev/null || ! command -v g++ >/dev/null; then
  apt-get update -qq && apt-get install -y -qq cmake gcc g++
fi
# --- end ffi ---
