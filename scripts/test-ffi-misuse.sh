#!/usr/bin/env bash
# The C ABI misuse program (ffi/tests/c/misuse.c: NULLs, bad lengths,
# misaligned pointers, a moved context with its old block freed, weights
# inside the context memory, bad scene blobs, stage-order misuse, the
# precedence of errors; every status checked) built against the release
# staticlib and run under valgrind (any invalid access, uninitialised read
# or leak fails it); then each entry point on a thread with the stack
# include/diffrefiner.h documents (release, x86_64), and on half of it,
# which must overflow. Then the same for aarch64-unknown-linux-gnu: the
# release staticlib cross-built, the program linked with
# aarch64-linux-gnu-gcc and run under qemu-aarch64 (user mode; no
# valgrind there): the misuse checks, then the stack check with the
# aarch64 figures. Needs gcc, valgrind, aarch64-linux-gnu-gcc and
# qemu-aarch64 (.ci/install.sh).
# PROFILE=test links the test-profile archive instead (x86_64 only; stack
# checks skipped: the documented figures are the release build's).
set -euo pipefail
cd "$(dirname "$0")/.."
profile="${PROFILE:-release}"
nice -n 5 cargo build -q -p diffrefiner-ffi --lib --profile "$profile"
dir="target/$([ "$profile" = test ] && echo debug || echo "$profile")"
exe="$dir/ffi-misuse"
gcc -std=c99 -pedantic -Wall -Wextra -Werror -O1 -g -Iinclude ffi/tests/c/misuse.c \
  "$dir/libdiffrefiner_ffi.a" -lgcc_s -lutil -lrt -lpthread -lm -ldl -lc -o "$exe"
valgrind -q --error-exitcode=1 --leak-check=full --errors-for-leak-kinds=definite,indirect \
  "$exe" weights
if [ "$profile" = release ] && [ "$(uname -m)" = x86_64 ]; then
  "$exe" weights --stack
fi

if [ "$profile" = release ]; then
  for tool in aarch64-linux-gnu-gcc qemu-aarch64; do
    command -v "$tool" >/dev/null || { echo "ffi misuse: $tool missing: bash .ci/install.sh" >&2; exit 1; }
  done
  target=aarch64-unknown-linux-gnu
  nice -n 5 cargo build -q -p diffrefiner-ffi --lib --release --target "$target"
  adir="target/$target/release"
  aexe="$adir/ffi-misuse"
  aarch64-linux-gnu-gcc -std=c99 -pedantic -Wall -Wextra -Werror -O1 -g -Iinclude \
    ffi/tests/c/misuse.c "$adir/libdiffrefiner_ffi.a" -lgcc_s -lutil -lrt -lpthread -lm -ldl -lc \
    -o "$aexe"
  qemu=(qemu-aarch64 -L /usr/aarch64-linux-gnu)
  echo "-- aarch64 (qemu-aarch64)"
  "${qemu[@]}" "$aexe" weights
  # The children that overflow on purpose make qemu print "uncaught target
  # signal 11"; only that line is dropped from stderr.
  err="$(mktemp)"
  trap 'rm -f "$err"' EXIT
  status=0
  "${qemu[@]}" "$aexe" weights --stack 2>"$err" || status=$?
  grep -v '^qemu: uncaught target signal 11 ' "$err" >&2 || true
  [ "$status" -eq 0 ] || { echo "ffi misuse: aarch64 stack check failed" >&2; exit 1; }
fi
echo "ffi misuse: ok"
