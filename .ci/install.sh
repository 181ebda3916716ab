#!/usr/bin/env bash
# Installs what a fresh machine lacks for the test suite. Idempotent.
set -euo pipefail
command -v rustup >/dev/null || { echo "rustup is required" >&2; exit 1; }
rustup toolchain list | grep -q '^nightly' || rustup toolchain install nightly --profile minimal
rustup target add thumbv7em-none-eabihf
rustup +nightly component add rust-src
rustup component add clippy rustfmt
