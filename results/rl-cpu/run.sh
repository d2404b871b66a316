#!/bin/bash
# The RL runs of results/rl-cpu/REPORT.md: at the `cpu` preset, internal RL on a frozen-base,
# a forced-switch and a co-trained metacontroller (α = 0.17) and raw-action RL on the base model,
# RL seeds 0-2 each, one thread per run, JOBS at a time. Each run waits for its upstream run, and
# a killed run resumes from its last iteration when the script is run again.
#   BASE=/tmp/rl/base META=/tmp/rl WORK=/tmp/rl/runs JOBS=2 TASK=post results/rl-cpu/run.sh
# where $META/meta-{frozen,forced,cotrain} were made by
#   tempo meta --preset cpu --set meta.kl_weight=0.17 [--set meta.forced_switch=true |
#              --set meta.base=cotrain] --data DATA --base BASE --out $META/meta-VARIANT
set -euo pipefail
TEMPO=${TEMPO:-tempo}
WORK=${WORK:-/tmp/rl/runs}
JOBS=${JOBS:-2}
TASK=${TASK:-post}
SEEDS=${SEEDS:-"0 1 2"}
# Raw-action RL fine-tunes the whole base model: the top of C.5.5's lr scan, not the code
# policy's 3e-3 (which moves the base by a KL of ~0.4 per iteration on one success).
RAW_LR=${RAW_LR:-3e-4}
mkdir -p "$WORK"
jobs=()
for s in $SEEDS; do
  for m in ${METHODS:-frozen raw forced cotrain}; do jobs+=("$m $s"); done
done
one() {
  local m=$1 s=$2
  local sets=(--set meta.kl_weight=0.17 --set rl.seed="$s" --set rl.task="$TASK")
  local out="$WORK/$m-$TASK-s$s" up dep
  [ -f "$out/summary.json" ] && return 0
  case $m in
    raw) up=(--base "$BASE"); sets+=(--set rl.method=raw --set rl.lr="$RAW_LR"); dep="$BASE" ;;
    frozen) up=(--meta "$META/meta-frozen"); dep="$META/meta-frozen" ;;
    forced) up=(--meta "$META/meta-forced"); sets+=(--set meta.forced_switch=true); dep="$META/meta-forced" ;;
    cotrain) up=(--meta "$META/meta-cotrain"); sets+=(--set meta.base=cotrain); dep="$META/meta-cotrain" ;;
  esac
  until [ -f "$dep/summary.json" ]; do sleep 20; done
  RAYON_NUM_THREADS=1 /usr/bin/time -v "$TEMPO" rl --preset cpu "${sets[@]}" "${up[@]}" --out "$out" \
    > "$out.log" 2>&1
}
export -f one
export TEMPO WORK BASE META TASK RAW_LR
printf '%s\n' "${jobs[@]}" | xargs -P "$JOBS" -L 1 bash -c 'one $0 $1'
