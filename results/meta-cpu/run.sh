#!/usr/bin/env bash
# Reproduces results/meta-cpu: the metacontroller jobs of sweeps/cpu.toml (Table A9's α grid ×
# seeds 0–2 × frozen / co-trained / forced switching, cpu preset) on one cpu dataset and base
# model, JOBS runs at a time with one thread each; then the sequence-embedder ablation (frozen,
# α = 0.17, seed 0, with meta.embedder = none | bidirectional | mean). Resumable: finished runs are skipped, an
# interrupted one is rerun. `tempo run sweeps/cpu.toml` runs the same jobs through the sweep
# store (and also the probe and control stages); this script exists to reuse a base model
# trained earlier (DATA=… BASE=…) instead of training another.
#
#   WORK=/tmp/meta-cpu JOBS=2 results/meta-cpu/run.sh      # then: python3 results/meta-cpu/table.py "$WORK"
set -euo pipefail
cd "$(dirname "$0")/../.."
WORK=${WORK:-/tmp/meta-cpu}
JOBS=${JOBS:-2}
DATA=${DATA:-$WORK/data}
BASE=${BASE:-$WORK/base}
mkdir -p "$WORK"
cargo build --release --quiet
export TEMPO=$PWD/target/release/tempo WORK DATA BASE
[ -f "$DATA/Dstar.mcap" ] || "$TEMPO" data --preset cpu --out "$DATA"
[ -f "$BASE/summary.json" ] || "$TEMPO" base --preset cpu --data "$DATA" --out "$BASE"

one() { # VARIANT ALPHA SEED [EMBEDDER]
    local v=$1 a=$2 s=$3 out="$WORK/$1-a$2-s$3${4:+-$4}" extra=(${4:+--set meta.embedder=$4})
    [ -f "$out/summary.json" ] && return 0
    rm -rf "$out"
    case $v in
        cotrain) extra+=(--set meta.base=cotrain) ;;
        forced) extra+=(--set meta.forced_switch=true) ;;
    esac
    RAYON_NUM_THREADS=1 "$TEMPO" meta --preset cpu --set "meta.kl_weight=$a" \
        --set "meta.seed=$s" "${extra[@]}" --base "$BASE" --data "$DATA" --out "$out" \
        >"$out.log" 2>&1 && echo "done $out" || echo "FAILED $out: see $out.log"
}
export -f one

# Frozen first, then one seed of each ablation, then the other seeds, then the embedders.
alphas="0 0.05 0.1 0.17 0.3 0.5 1"
{
    for s in 0 1 2; do for a in $alphas; do echo "frozen $a $s"; done; done
    for v in cotrain forced; do for a in $alphas; do echo "$v $a 0"; done; done
    for v in cotrain forced; do for s in 1 2; do for a in $alphas; do echo "$v $a $s"; done; done; done
    for e in none bidirectional mean; do echo "frozen 0.17 0 $e"; done
} | xargs -P "$JOBS" -L 1 bash -c 'one "$@"' _
