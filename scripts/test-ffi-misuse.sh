#!/usr/bin/env bash
# The C ABI misuse program (ffi/tests/c/misuse.c: NULLs, bad lengths,
# misaligned pointers, a moved context with its old block freed, weights
# inside the context memory, bad scene blobs, stage-order misuse, the
# precedence of errors; every status checked) built against the release
# staticlib and run under valgrind (any invalid access, uninitialised read
# or leak fails it); then each entry point on a thread with the stack
# include/diffrefiner.h documents (release, x86_64), and on half of it,
# which must overflow. Needs gcc and valgrind (.ci/install.sh).
# PROFILE=test links the test-profile archive instead (stack check skipped:
# the documented figures are the release build's).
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
echo "ffi misuse: ok"
