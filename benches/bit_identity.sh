#!/usr/bin/env bash
# Shows that a change left every number alone: runs the identity sweeps (benches/identity/*.toml:
# every stage at a few hundred steps, at the ci and cpu presets, each metacontroller switch once)
# with a baseline commit and with the working tree, and compares the two stores job by job
# (benches/identity/compare.py: weights, datasets and traces byte for byte, metrics without timings).
#
# Usage: benches/bit_identity.sh [BASELINE_REV] [--log-changed STAGE ...]
#   BASELINE_REV defaults to HEAD (did the uncommitted change alter any number?). The architecture
#   change was checked with `benches/bit_identity.sh 8bc1f23 --log-changed meta` at ede5188 (the
#   metacontroller's metrics.jsonl changed format on purpose). Takes ~5 minutes on 2 cores; work
#   files go to target/identity/.
set -euo pipefail
cd "$(dirname "$0")/.."
rev=$(git rev-parse --short "${1:-HEAD}^{commit}")
shift || true
work=$PWD/target/identity
mkdir -p "$work"
if [ ! -x "$work/baseline-$rev/tempo" ]; then
  rm -rf "$work/src-$rev"
  git worktree add --detach --force "$work/src-$rev" "$rev" >/dev/null
  (cd "$work/src-$rev" && cargo build --release --quiet --target-dir "$work/target-baseline")
  mkdir -p "$work/baseline-$rev"
  cp "$work/target-baseline/release/tempo" "$work/baseline-$rev/tempo"
  git worktree remove --force "$work/src-$rev"
fi
cargo build --release --quiet
status=0
for preset in ci cpu; do
  sweep=benches/identity/$preset.toml
  for side in baseline candidate; do
    rm -rf "$work/$side/identity-$preset"
    bin=$([ $side = baseline ] && echo "$work/baseline-$rev/tempo" || echo target/release/tempo)
    # One job at a time with both cores, for both builds alike (numbers should not depend on it).
    TEMPO_NO_PROGRESS=1 "$bin" run "$sweep" --results "$work/$side" --jobs 1 --cores 2 >"$work/$side-$preset.log" 2>&1 \
      || { echo "$side run of $sweep failed; see $work/$side-$preset.log"; exit 2; }
  done
  python3 benches/identity/compare.py "$work/baseline/identity-$preset" "$work/candidate/identity-$preset" "$@" || status=1
done
exit $status
