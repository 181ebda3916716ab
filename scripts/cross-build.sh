#!/usr/bin/env bash
# Builds the core (`-p diffrefiner`) and the C ABI staticlib
# (`-p diffrefiner-ffi`) for every embedded target it
# supports: Cortex-M7/M4F, Cortex-M33, RISC-V without FPU, bare-metal AArch64.
# PROFILE (default `release`; scripts/test.sh uses `ci-cross`, the release
# options without fat LTO: the check is that it builds). The rustup targets
# come from .ci/install.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
PROFILE="${PROFILE:-release}"

TARGETS=(
  thumbv7em-none-eabihf
  thumbv8m.main-none-eabihf
  riscv32imac-unknown-none-elf
  aarch64-unknown-none
)
for t in "${TARGETS[@]}"; do
  echo "-- $t" >&2
  nice -n 19 cargo build -q -p diffrefiner --profile "$PROFILE" --target "$t"
  # The C ABI's staticlib too (cargo drops the cdylib on bare metal).
  nice -n 19 cargo build -q -p diffrefiner-ffi --profile "$PROFILE" --lib --target "$t" 2>&1 \
    | { grep -v -e "dropping unsupported crate type .cdylib." -e "^$" || true; } >&2
  test -f "target/$t/$PROFILE/libdiffrefiner_ffi.a"
done
