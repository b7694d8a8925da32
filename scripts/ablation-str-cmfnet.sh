#!/usr/bin/env bash
# The STR-CMFNet ablation of the paper (FRM and cross-attention on / off) on
# the simulated fruit-grasping preset, K seeds per variant.
#   scripts/ablation-str-cmfnet.sh OUT [EPISODES] [EPOCHS] [SEEDS]
# Each variant's folder holds its runs and a report over seeds (mean, sd).
set -euo pipefail
out=${1:?usage: $0 OUT [EPISODES] [EPOCHS] [SEEDS]}
episodes=${2:-800}
epochs=${3:-10}
seeds=${4:-3}
bin=${VITAC:-target/debug/vitac}
mkdir -p "$out"
for variant in "full full on" "frm-only full off" "cross-attn-only off on" "neither off off"; do
  set -- $variant
  start=$(date +%s)
  "$bin" --quiet train --model str-cmfnet --preset small --sim fruit-grasp \
    --episodes "$episodes" --epochs "$epochs" --lr 2e-3 --patience 0 --seeds "$seeds" \
    --frm "$2" --cross-attn "$3" --out "$out/$1" | tee "$out/$1.log"
  echo "$1: $(( $(date +%s) - start )) s" | tee -a "$out/times.txt"
done
