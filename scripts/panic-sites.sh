#!/usr/bin/env bash
# Counts the panic paths the linker kept in the Cortex-M7 release firmware
# (firmware/cortex-m7, built by scripts/qemu-cortex-m7.sh or here): direct
# calls and branches to core's panic entry points (core::panicking::*,
# panic_bounds_check, slice_*index*_fail, unwrap_failed, expect_failed,
# cell borrow panics, ...) from the disassembly (llvm-objdump of rustup's
# llvm-tools). Prints
#   total=<n> load=<n> plan=<n>
# on stdout: every site in the image; the sites in functions reachable
# (call graph, direct calls only) from `Model::from_bytes`; and those
# reachable from `Net::plan` / `Net::plan_begin` / `Net::plan_step` (the
# int8 plan the firmware runs, one-shot and time-sliced). The sites
# per function go to stderr. Fails if the image or a root is missing.
# Options: --no-build (use the existing ELF), --max-plan N (fail if plan > N).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
ELF="$ROOT/target/firmware/thumbv7em-none-eabihf/release/diffrefiner-cortex-m7"
build=1
max_plan=""
while [ $# -gt 0 ]; do
  case "$1" in
    --no-build) build=0 ;;
    --max-plan) max_plan="$2"; shift ;;
    *) echo "panic-sites: unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done
BIN="$(rustc --print sysroot)/lib/rustlib/$(rustc -vV | sed -n 's/^host: //p')/bin"
[ -x "$BIN/llvm-objdump" ] || { echo "llvm-objdump missing: rustup component add llvm-tools" >&2; exit 1; }
[ "$build" -eq 0 ] || (cd "$ROOT/firmware/cortex-m7" && nice -n 19 cargo build --release --locked >&2)
[ -f "$ELF" ] || { echo "panic-sites: $ELF missing" >&2; exit 1; }

"$BIN/llvm-objdump" -d --no-show-raw-insn -C "$ELF" | awk -v max_plan="$max_plan" '
  # Panic entry points: core panicking, index / slice checks, unwrap, RefCell.
  function is_panic(f) {
    return f ~ /^core::panicking::/ || f ~ /panic_bounds_check|slice_(start_|end_)?index_.*fail|slice_index_fail|unwrap_failed|expect_failed|panic_already_(mutably_)?borrowed|assert_failed|panic_fmt|panic_const|begin_panic|rust_panic|option::expect_failed|str_index_overflow_fail/
  }
  # Readable name: drop the hash suffix, decode the legacy $..$ escapes.
  function pretty(f) {
    sub(/::h[0-9a-f]+$/, "", f)
    gsub(/\$LT\$/, "<", f); gsub(/\$GT\$/, ">", f); gsub(/\$u20\$/, " ", f)
    gsub(/\$C\$/, ",", f); gsub(/\$RF\$/, "\\&", f); gsub(/\$u7b\$/, "{", f)
    gsub(/\$u7d\$/, "}", f); gsub(/\.\./, "::", f); sub(/^_</, "<", f)
    return f
  }
  /^[0-9a-f]+ <.*>:$/ {
    fn = $0; sub(/^[0-9a-f]+ </, "", fn); sub(/>:$/, "", fn)
    names[fn] = 1
    next
  }
  # A direct call or branch (b, bl, b.w, bne.w, ...) to the start of a function.
  fn != "" && $0 ~ /\tb[a-z.]*\t(0x)?[0-9a-f]+ <[^>]*>/ {
    t = $0; sub(/^.*\tb[a-z.]*\t(0x)?[0-9a-f]+ </, "", t); sub(/>.*$/, "", t)
    if (t ~ /\+0x[0-9a-f]+$/ || t == fn) next
    if (!((fn, t) in edge)) { edge[fn, t] = 1; nedges++; from[nedges] = fn; to[nedges] = t }
    if (is_panic(t) && !is_panic(fn)) { sites[fn]++ }
  }
  END {
    nload = 0; nplan = 0
    for (f in names) {
      if (f ~ /^diffrefiner::model::Model::from_bytes/) { load[f] = 1; nload++ }
      # The plan is plan_begin + plan_step until done (Net::plan, a loop
      # over them, is inlined): the time-sliced entry points and
      # Net::plan where it is a function of its own.
      if (f ~ /^diffrefiner::model::Net(<|\$LT\$).*::plan(_begin|_step|_step_into)?::/) { plan[f] = 1; nplan++ }
    }
    if (nload == 0 || nplan == 0) {
      print "panic-sites: Model::from_bytes or Net::plan / plan_begin / plan_step not found in the image (inlined?)" > "/dev/stderr"
      exit 1
    }
    # Reachability over direct calls, to a fixed point.
    do {
      changed = 0
      for (i = 1; i <= nedges; i++) {
        if ((from[i] in load) && !(to[i] in load)) { load[to[i]] = 1; changed = 1 }
        if ((from[i] in plan) && !(to[i] in plan)) { plan[to[i]] = 1; changed = 1 }
      }
    } while (changed)
    total = 0; nl = 0; np = 0
    for (f in sites) {
      total += sites[f]
      where = ""
      if (f in load) { nl += sites[f]; where = where " load" }
      if (f in plan) { np += sites[f]; where = where " plan" }
      printf "%5d %s%s\n", sites[f], pretty(f), (where == "" ? "" : "  [" substr(where, 2) "]") | "sort -k2 >&2"
    }
    close("sort -k2 >&2")
    printf "total=%d load=%d plan=%d\n", total, nl, np
    if (max_plan != "" && np > max_plan + 0) {
      printf "panic-sites: %d panic sites on the plan path (at most %d allowed)\n", np, max_plan > "/dev/stderr"
      exit 1
    }
  }'
