#!/usr/bin/env bash
# Instructions per int8 plan on aarch64 (Linux, user mode): the demo scenes
# planned by tools/examples/plan_count.rs under qemu-aarch64 with a
# counting plugin (scripts/qemu-plugin/insn_count.c: every executed guest
# instruction), once with --plans 0 and once with --plans N; the
# difference over N is the mean per plan (loading, start-up and exit
# cancel out). Deterministic: the same binary gives the same counts.
# Prints `isa=<level> plans=<N> instructions_per_plan=<n>` per level
# (`DIFFREFINER_ISA`: `sdot`, the best of QEMU's default CPU, `neon`, then
# `portable`) and the hashes the plans gave (which must equal the
# firmware's).
# Usage: bash scripts/aarch64-instructions.sh [N]   (default 10: each of
# the 5 scenes twice)
set -euo pipefail
cd "$(dirname "$0")/.."
N="${1:-10}"
command -v qemu-aarch64 >/dev/null || { echo "qemu-aarch64 missing: bash .ci/install.sh" >&2; exit 1; }
PLUGIN=target/qemu-plugin/insn_count.so
mkdir -p target/qemu-plugin
gcc -shared -fPIC -O2 -Wall -Werror -o "$PLUGIN" scripts/qemu-plugin/insn_count.c
cargo build -q --release -p diffrefiner-tools --example plan_count --target aarch64-unknown-linux-gnu
BIN=target/aarch64-unknown-linux-gnu/release/examples/plan_count
# count ISA PLANS: the process's instruction count (its hashes to $out).
out="$(mktemp)"
trap 'rm -f "$out" "$out.log"' EXIT
count() {
  DIFFREFINER_ISA="$1" qemu-aarch64 -L /usr/aarch64-linux-gnu -plugin "$PLUGIN" -d plugin \
    -D "$out.log" "$BIN" --plans "$2" > "$out"
  sed -n 's/^instructions=//p' "$out.log"
}
for isa in sdot neon portable; do
  base="$(count "$isa" 0)"
  total="$(count "$isa" "$N")"
  echo "isa=$isa plans=$N instructions_per_plan=$(( (total - base) / N ))"
  sort -u "$out" | sed "s/^/  $isa /"
done
