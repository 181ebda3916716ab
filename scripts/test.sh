#!/usr/bin/env bash
# Runs every check of the project: the no_std builds of the core, clippy's
# panic-freedom lints on the core, and the whole workspace's tests.
# Needs the rustup components that .ci/run installs (`bash .ci/install.sh`).
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== core builds for thumbv7em-none-eabihf (stable, prebuilt core)"
cargo build -p diffrefiner --release --target thumbv7em-none-eabihf

echo "== core builds with -Z build-std=core (no alloc, no std)"
cargo +nightly build -p diffrefiner --release -Z build-std=core --target thumbv7em-none-eabihf

echo "== clippy: no unwrap/expect/panic in the core"
cargo clippy -p diffrefiner --lib -- -D warnings -D clippy::unwrap_used -D clippy::expect_used -D clippy::panic

echo "== formatting"
cargo fmt --all --check

echo "== clippy: the trainer uses deterministic float math only (clippy.toml)"
cargo clippy -p diffrefiner-train --all-targets -- -D clippy::disallowed_methods

# --- ffi ---
echo "== ffi staticlib builds for thumbv7em-none-eabihf"
cargo build -p diffrefiner-ffi --release --target thumbv7em-none-eabihf

echo "== ffi: CMake example (cargo-built staticlib + C99 control loop)"
scripts/test-cmake.sh
# --- end ffi ---

echo "== workspace tests"
cargo test --workspace
