#!/usr/bin/env bash
# Runs the core's tests (kernels, format, reference checks, the int8 plan
# of the firmware's demo scenes) for aarch64-unknown-linux-gnu under
# qemu-aarch64, to show the core computes the same bits on a 64-bit ARM as
# on the x86-64 host.
# Linker and runner: .cargo/config.toml; packages: .ci/install.sh.
# Extra arguments go to `cargo test` (e.g. `--test firmware_hash -- --include-ignored`).
set -euo pipefail
cd "$(dirname "$0")/.."
nice -n 19 cargo test -p diffrefiner --target aarch64-unknown-linux-gnu "$@"
