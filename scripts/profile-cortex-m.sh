#!/usr/bin/env bash
# Where the Cortex-M firmware's instructions go: runs the release firmware
# (built by scripts/qemu-cortex-m.sh, which this calls first) under QEMU with
# a counting plugin (scripts/qemu-plugin/insn_profile.c: every executed
# instruction counted at its address) and prints the functions that executed
# the most instructions, per plan: the run plans each of the firmware's N
# demo scenes twice (one-shot and time-sliced), so counts are divided by
# 2 · N. Calibration, stack painting and the slice meter are in the run but
# are not plans (they show as diffrefiner_cortex_m7::* lines).
#
#   bash scripts/profile-cortex-m.sh [--cpu cortex-m7|cortex-m33] [--top K] [--lines NAME]
#
# --lines NAME: instead, the source lines of the functions whose mangled
# name contains NAME, with their instructions per plan (from llvm-objdump
# -d -l of the image). Needs gcc (the plugin), rustup's llvm-tools
# (llvm-nm, llvm-objdump) and qemu-system-arm.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
CPU=cortex-m7 TOP=40 LINES=""
while [ $# -gt 0 ]; do
  case "$1" in
    --cpu) CPU="${2:-}"; shift 2 ;;
    --top) TOP="${2:-}"; shift 2 ;;
    --lines) LINES="${2:-}"; shift 2 ;;
    *) echo "usage: $0 [--cpu cortex-m7|cortex-m33] [--top K] [--lines NAME]" >&2; exit 2 ;;
  esac
done
# shellcheck source=scripts/cortex-m-machine.sh
. "$ROOT/scripts/cortex-m-machine.sh"
cortex_m_machine "$CPU" || { echo "profile-cortex-m: unknown --cpu $CPU" >&2; exit 2; }
TOOLS="$(rustc --print sysroot)/lib/rustlib/$(rustc -vV | sed -n 's/^host: //p')/bin"
[ -x "$TOOLS/llvm-nm" ] || { echo "llvm-tools missing: rustup component add llvm-tools" >&2; exit 1; }
ELF="$ROOT/target/firmware/$TARGET/release/diffrefiner-cortex-m7"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT

scenes="$(bash "$ROOT/scripts/qemu-cortex-m.sh" --cpu "$CPU" 2>/dev/null | grep -c '^scene=')"
gcc -O2 -shared -fPIC -o "$WORK/insn_profile.so" "$ROOT/scripts/qemu-plugin/insn_profile.c"
timeout "${QEMU_TIMEOUT:-600}" qemu-system-arm -machine "$MACHINE" -cpu "$CPU" -nographic \
  -semihosting-config enable=on,target=native -icount shift=0 \
  -plugin "$WORK/insn_profile.so,out=$WORK/counts" -kernel "$ELF" </dev/null >"$WORK/out" 2>&1
[ -s "$WORK/counts" ] || { echo "profile-cortex-m: the plugin wrote no counts" >&2; exit 1; }
plans=$((2 * scenes))

if [ -n "$LINES" ]; then
  # Every function whose (mangled) name holds LINES, disassembled with its
  # source lines; each instruction's count added to the line above it.
  "$TOOLS/llvm-nm" -n --print-size --radix=d "$ELF" | awk -v pat="$LINES" \
    'NF >= 4 && ($3 == "t" || $3 == "T") && index($4, pat) { printf "%d %d\n", $1 - $1 % 2, $1 - $1 % 2 + $2 }' \
    | while read -r lo hi; do
        "$TOOLS/llvm-objdump" -d -l --no-show-raw-insn --start-address="$lo" --stop-address="$hi" "$ELF"
      done >"$WORK/dis"
  awk -v plans="$plans" -v top="$TOP" '
    NR == FNR { n[$1] = $3; next }
    /^; \// || /^\// { k = split($0, p, "/"); src = p[k - 1] "/" p[k]; next }
    match($0, /^ *[0-9a-f]+:/) { a = substr($0, RSTART, RLENGTH - 1); gsub(/ /, "", a); c[src] += n[a]; t += n[a] }
    END { for (s in c) if (c[s] > 0) printf "%12.0f %5.1f%% %s\n", c[s] / plans, 100 * c[s] / t, s }
  ' "$WORK/counts" "$WORK/dis" | sort -rn | head -n "$TOP"
  exit 0
fi

# Functions: symbols sorted by address (Thumb bit cleared), the counted
# addresses sorted, one merge walk.
"$TOOLS/llvm-nm" -n --print-size --radix=d -C "$ELF" \
  | awk 'NF >= 4 && ($3 == "t" || $3 == "T" || $3 == "w" || $3 == "W") {
           a = $1 - $1 % 2; name = $4; for (i = 5; i <= NF; i++) name = name " " $i
           print a, $2, name }' | sort -n -k1,1 >"$WORK/syms"
sort -n -k2,2 "$WORK/counts" >"$WORK/sorted"
awk -v plans="$plans" '
  NR == FNR { lo[++m] = $1; sz[m] = $2; $1 = ""; $2 = ""; sub(/^  /, ""); nm[m] = $0; next }
  { pc = $2 + 0; while (j < m && lo[j + 1] <= pc) j++
    name = (j > 0 && pc < lo[j] + (sz[j] > 0 ? sz[j] : 1)) ? nm[j] : "?"
    c[name] += $3; t += $3 }
  END { for (s in c) printf "%12.0f %5.1f%% %s\n", c[s] / plans, 100 * c[s] / t, s
        printf "%12.0f total (per plan; %d plans)\n", t / plans, plans > "/dev/stderr" }
' "$WORK/syms" "$WORK/sorted" | sort -rn | head -n "$TOP"
