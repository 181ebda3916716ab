#!/usr/bin/env bash
# Keeps the kernel layer's rule (docs/ARCHITECTURE.md, "The kernel layer"):
#  1. the reference kernel files (src/kernels/*.rs but the module root and
#     testutil.rs) hold no SIMD and use no optimised code: outside their
#     `#[cfg(test)]` items (the tests that run the optimised kernels
#     against them), no `core::arch`, `target_feature`, `#[cfg(target_arch`,
#     `is_x86_feature_detected`, nor a path into `opt`;
#  2. the optimised kernels are one directory per family,
#     src/kernels/opt/<kernel>/, holding `mod.rs` (the portable code and the
#     dispatch) and one file per architecture (x86.rs, arm_dsp.rs,
#     neon.rs); beside them only opt/mod.rs and opt/isa.rs (the run-time
#     level); `core::arch` and `#[target_feature]` only in a
#     per-architecture file or isa.rs;
#  3. the stage code (src/perception.rs, src/proposal.rs, src/refiner/,
#     src/blocks.rs) never chooses an instruction set: no `isa::`, `Isa`,
#     `vectorised`, `is_x86_feature_detected`, `target_arch`,
#     `target_feature` or `core::arch` (the dispatch is in the opt kernels).
# Plain grep / awk over the source: well under a second.
set -euo pipefail
cd "$(dirname "$0")/.."
fail=0

# The file's code outside `#[cfg(test)]` / `#[cfg(all(test, …))]` items
# (a one-line item, or a block up to its closing `}` in column 0), with
# `//` comments stripped, as `path:line:text`.
code_outside_tests() {
  awk -v f="$1" '
    skip == 2 { if ($0 == "}") skip = 0; next }
    skip == 1 {
      if ($0 ~ /^#\[/) next
      if ($0 ~ /\{$/) { skip = 2; next }
      if ($0 ~ /;$/) skip = 0
      next
    }
    /^#\[cfg\((all\()?test[,)]/ { skip = 1; next }
    { sub(/\/\/.*$/, ""); print f ":" NR ":" $0 }
  ' "$1"
}

# 1. Reference kernels.
for f in src/kernels/*.rs; do
  case "$f" in src/kernels/mod.rs | src/kernels/testutil.rs) continue ;; esac
  if hits="$(code_outside_tests "$f" | grep -E 'core::arch|target_feature|#\[cfg\(target_arch|is_x86_feature_detected|\bopt::|use (super|crate::kernels)::opt\b')"; then
    echo "$hits"
    echo "check-kernel-rule: reference kernel $f uses SIMD or opt/ (above): move it to src/kernels/opt/<kernel>/" >&2
    fail=1
  fi
done

# 2. The opt layout.
while read -r f; do
  case "$f" in
    src/kernels/opt/mod.rs | src/kernels/opt/isa.rs) ;;
    src/kernels/opt/*/mod.rs | src/kernels/opt/*/x86.rs | src/kernels/opt/*/arm_dsp.rs | src/kernels/opt/*/neon.rs)
      [ "$(tr -cd / <<<"$f" | wc -c)" -eq 4 ] || {
        echo "check-kernel-rule: $f: one directory level per kernel family (src/kernels/opt/<kernel>/<file>)" >&2
        fail=1
      }
      ;;
    *)
      echo "check-kernel-rule: $f: opt/ holds mod.rs, isa.rs and src/kernels/opt/<kernel>/{mod,x86,arm_dsp,neon}.rs only" >&2
      fail=1
      ;;
  esac
done < <(find src/kernels/opt -name '*.rs' | LC_ALL=C sort)
for f in src/kernels/opt/mod.rs src/kernels/opt/*/mod.rs; do
  if hits="$(sed 's://.*$::' "$f" | grep -nE 'core::arch|target_feature')"; then
    echo "$f: $hits"
    echo "check-kernel-rule: $f: core::arch and #[target_feature] belong in the family's per-architecture file" >&2
    fail=1
  fi
done

# 3. Stage code.
stages=(src/perception.rs src/proposal.rs src/blocks.rs src/refiner/*.rs)
if hits="$(grep -nE '\bisa::|\bIsa\b|\bvectorised\b|is_x86_feature_detected|target_arch|target_feature|core::arch' "${stages[@]}")"; then
  echo "$hits"
  echo "check-kernel-rule: stage code chooses an instruction set (above): call an opt kernel that dispatches" >&2
  fail=1
fi

[ "$fail" -eq 0 ] && echo "check-kernel-rule: reference kernels without SIMD, opt/<kernel>/{mod,<arch>}.rs, stages without ISA choices"
exit "$fail"
