#!/usr/bin/env bash
# Builds the Cortex-M firmware (firmware/cortex-m7, release) and runs it under
# QEMU. `--cpu cortex-m7` (the default; scripts/qemu-cortex-m7.sh): thumbv7em
# on the mps2-an500 machine; `--cpu cortex-m33`: thumbv8m.main with the DSP
# extension on mps2-an505 (secure state). Prints only the per-scene lines on
# stdout
#   scene=<name> hash=<hex> instructions=<n> stack_bytes=<n> max_slice_instructions=<n>
# (max_slice_instructions: the largest slice of the time-sliced plan of
# the scene, plan_begin included; the firmware fails if that plan's hash
# differs from the one-shot plan's). On the Cortex-M7 it fails if a
# scene's max_slice_instructions exceeds SLICE_BUDGET (default 2 000 000,
# issue 19: ≈ 3.5 ms at 600 MHz; the M33 is not held to it).
# (build output and the firmware's diagnostics go to stderr) and fails if
# the build or QEMU fails, QEMU times out, or no scene line was printed.
# The firmware itself checks every scene ran (it exits non-zero otherwise).
# On the Cortex-M7 it then runs the firmware's second image, ffi_stack
# (src/bin/ffi_stack.rs): each C entry point's stack, measured by painting,
# printed on stderr as
#   ffi_stack entry=<dr_name> weights=<int8|f32|-> bytes=<n> documented=<n>
# and failing if one exceeds its figure in include/diffrefiner.h (those
# figures are the Cortex-M7's; the M33 build runs the planner image only).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
FW="$ROOT/firmware/cortex-m7"
CPU=cortex-m7
while [ $# -gt 0 ]; do
  case "$1" in
    --cpu) CPU="${2:-}"; shift 2 ;;
    *) echo "usage: $0 [--cpu cortex-m7|cortex-m33]" >&2; exit 2 ;;
  esac
done
# shellcheck source=scripts/cortex-m-machine.sh
. "$ROOT/scripts/cortex-m-machine.sh"
cortex_m_machine "$CPU" || { echo "qemu-cortex-m: unknown --cpu $CPU (cortex-m7 or cortex-m33)" >&2; exit 2; }
ELF="$ROOT/target/firmware/$TARGET/release/diffrefiner-cortex-m7"
FFI_ELF="$ROOT/target/firmware/$TARGET/release/ffi_stack"
TIMEOUT="${QEMU_TIMEOUT:-300}"
QEMU=(qemu-system-arm -machine "$MACHINE" -cpu "$CPU" -nographic
  -semihosting-config enable=on,target=native -icount shift=0 -kernel)

command -v qemu-system-arm >/dev/null || { echo "qemu-system-arm missing: bash .ci/install.sh" >&2; exit 1; }
# Both images (blank lines dropped). The firmware links the C ABI's rlib
# (diffrefiner-capi), not the diffrefiner-ffi staticlib / cdylib crate, so
# cargo no longer warns about a cdylib dropped on bare metal.
BINS=()
[ "$CPU" = cortex-m7 ] || BINS=(--bin diffrefiner-cortex-m7)
(cd "$FW" && nice -n 19 cargo build --release --locked --target "$TARGET" "${BINS[@]}" 2>&1) \
  | { grep -v -e "^$" || true; } >&2
# Flash (text = vectors + code + weights) and RAM (bss) of the image, if
# rustup's llvm-tools are installed.
SIZE="$(rustc --print sysroot)/lib/rustlib/$(rustc -vV | sed -n 's/^host: //p')/bin/llvm-size"
[ -x "$SIZE" ] && "$SIZE" "$ELF" >&2

out="$(mktemp)"
trap 'rm -f "$out"' EXIT
# run_image ELF: the image under QEMU (output in $out), its status in $status.
run_image() {
  status=0
  nice -n 19 timeout "$TIMEOUT" "${QEMU[@]}" "$1" </dev/null >"$out" || status=$?
}

run_image "$ELF"
grep -v '^scene=' "$out" >&2 || true
grep '^scene=' "$out" || true
if [ "$status" -ne 0 ]; then
  echo "qemu-cortex-m ($CPU): QEMU exited with status $status (124 = timeout)" >&2
  exit 1
fi
if ! grep -Eq '^scene=[a-z0-9_]+ hash=[0-9a-f]{16} instructions=[0-9]+ stack_bytes=[0-9]+ max_slice_instructions=[0-9]+$' "$out"; then
  echo "qemu-cortex-m ($CPU): no scene line in the firmware's output" >&2
  exit 1
fi

[ "$CPU" = cortex-m7 ] || exit 0
SLICE_BUDGET="${SLICE_BUDGET:-2000000}"
over="$(sed -n 's/^scene=\([a-z0-9_]*\) .* max_slice_instructions=\([0-9]*\)$/\1 \2/p' "$out" \
  | awk -v max="$SLICE_BUDGET" '$2 > max')"
if [ -n "$over" ]; then
  echo "qemu-cortex-m ($CPU): a slice above SLICE_BUDGET=$SLICE_BUDGET instructions: $over" >&2
  exit 1
fi
# The C ABI's stack (a panic there spins in the ffi crate's handler: the
# timeout reports it).
run_image "$FFI_ELF"
cat "$out" >&2
if [ "$status" -ne 0 ]; then
  echo "qemu-cortex-m ($CPU): ffi_stack failed (QEMU status $status, 124 = timeout)" >&2
  exit 1
fi
if ! grep -Eq '^ffi_stack entry=dr_plan weights=int8 bytes=[0-9]+ documented=[0-9]+$' "$out"; then
  echo "qemu-cortex-m ($CPU): no ffi_stack line in its output" >&2
  exit 1
fi
