#!/usr/bin/env bash
# Configures, builds and runs the CMake example (examples/cmake): cargo
# builds the staticlib, CMake links examples/c/control_loop.c against it.
# Needs cmake, gcc (.ci/install.sh). PROFILE=test reuses the test build.
set -euo pipefail
cd "$(dirname "$0")/.."
build="${BUILD_DIR:-target/cmake-example}"
cmake -S examples/cmake -B "$build" -DDIFFREFINER_CARGO_PROFILE="${PROFILE:-release}" >/dev/null
cmake --build "$build"
# The float and the int8 blob: 20 ticks planned and the fallback shown.
for weights in weights/diffrefiner-f32.bin weights/diffrefiner-int8.bin; do
  out="$("$build/control_loop" "$weights" weights/demo)"
  echo "$weights:"
  # Here-strings, not `echo | …`: under pipefail, `head` or `grep -q`
  # closing the pipe early killed echo with SIGPIPE (status 141), at random.
  head -4 <<<"$out"
  # With the safety filter on: a plan as the network selected it (flags 0),
  # reselected (4) or braking (9, DR_FLAG_FALLBACK | DR_FLAG_SAFETY_BRAKE).
  test "$(grep -cE '^tick .* status 0 \(ok\) flags (0|4|9) ' <<<"$out")" -eq 20
  grep -q '^tick 20 .* status 7 .* flags 1 ' <<<"$out"
done
echo "cmake example: ok"
