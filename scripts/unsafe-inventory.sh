#!/usr/bin/env bash
# Checks the unsafe inventory of docs/UNSAFE.md against the source: for
# every .rs file under src/, ffi/src/ and ffi/capi/src/ (test code
# included), the number of `unsafe { ... }` blocks and of `unsafe fn`
# declarations, counted on the code with `//` comments stripped. Fails, listing the differences, when a
# count differs from the table's row or a file with unsafe has no row.
# `--print` prints the table rows as they should be (to paste after a change).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
DOC="$ROOT/docs/UNSAFE.md"
cd "$ROOT"

count() { # file -> "blocks fns"
  local code
  code="$(sed 's://.*$::' "$1")"
  printf '%s %s\n' \
    "$(grep -oE '\bunsafe[[:space:]]*\{' <<<"$code" | wc -l)" \
    "$(grep -oE '\bunsafe[[:space:]]+(extern[[:space:]]+"[^"]*"[[:space:]]+)?fn\b' <<<"$code" | wc -l)"
}

actual="$(find src ffi/src ffi/capi/src -name '*.rs' | LC_ALL=C sort | while read -r f; do
  read -r b n < <(count "$f")
  [ "$b" -eq 0 ] && [ "$n" -eq 0 ] || echo "$f $b $n"
done)"

if [ "${1:-}" = "--print" ]; then
  while read -r f b n; do echo "| \`$f\` | $b | $n |"; done <<<"$actual"
  exit 0
fi

# Table rows: | `path` | blocks | fns | ...
documented="$(sed -nE 's/^\| `([^`]+\.rs)` \| *([0-9]+) *\| *([0-9]+) *\|.*/\1 \2 \3/p' "$DOC" | LC_ALL=C sort)"
if [ "$actual" != "$documented" ]; then
  echo "unsafe-inventory: docs/UNSAFE.md is out of date (file blocks fns; < source, > doc):" >&2
  diff <(echo "$actual") <(echo "$documented") | grep '^[<>]' >&2 || true
  echo "run scripts/unsafe-inventory.sh --print for the current rows" >&2
  exit 1
fi
total_b=$(awk '{b += $2} END {print b}' <<<"$actual")
total_f=$(awk '{f += $3} END {print f}' <<<"$actual")
echo "unsafe-inventory: $(wc -l <<<"$actual") files, $total_b unsafe blocks, $total_f unsafe fns: docs/UNSAFE.md matches"
