#!/usr/bin/env bash
# STR-CMFNet's Table 3 (modality: vision only, tactile only, both) and
# Table 4 (FRM / cross-attention ablation) on simulated fruit grasps: every
# row trained with the same K seeds on one fixed split (--split-seed), so
# `vitac compare` pairs them episode by episode (McNemar, paired intervals).
#   scripts/tables-str-cmfnet.sh OUT [EPISODES] [EPOCHS] [SEEDS] [TABLES]
# TABLES: "3 4" (default), "3" or "4". Extra train flags via $TRAIN_FLAGS
# (e.g. TRAIN_FLAGS=--online). Finished rows are kept: rerun to resume.
set -euo pipefail
# shellcheck disable=SC2086 # $baselines and $TRAIN_FLAGS are lists of flags
out=${1:?usage: $0 OUT [EPISODES] [EPOCHS] [SEEDS] [TABLES]}
episodes=${2:-1500}
epochs=${3:-10}
seeds=${4:-3}
tables=${5:-3 4}
bin=${VITAC:-target/debug/vitac}
mkdir -p "$out"

row() { # NAME, then train flags
  local name=$1; shift
  if [ -f "$out/$name/seed-$((seeds - 1))/test_predictions.json" ]; then
    return
  fi
  rm -rf "$out/$name"
  local start
  start=$(date +%s)
  "$bin" --quiet train --model str-cmfnet --preset small --sim fruit-grasp \
    --episodes "$episodes" --epochs "$epochs" --lr 2e-3 --patience 0 \
    --seeds "$seeds" --split-seed 0 ${TRAIN_FLAGS:-} "$@" --out "$out/$name" \
    | tee "$out/$name.log"
  echo "$name: $(( $(date +%s) - start )) s" | tee -a "$out/times.txt"
}

# The sensor-free bar and the tactile-statistics reference, on the same split.
for b in force-object tactile-statistics; do
  [ -f "$out/$b/test_predictions.json" ] || "$bin" --quiet baseline --features "$b" \
    --model str-cmfnet --preset small --sim fruit-grasp --episodes "$episodes" \
    --split-seed 0 --out "$out/$b"
done
baselines="--row force-object=$out/force-object --row tactile-statistics=$out/tactile-statistics"

for t in $tables; do
  case $t in
    3)
      row both
      row tactile-only --set modality=tactile
      row vision-only --set modality=vision
      "$bin" compare --row both="$out/both" --row tactile-only="$out/tactile-only" \
        --row vision-only="$out/vision-only" $baselines --reference both --out "$out/table3"
      ;;
    4)
      row both
      row frm-only --set cross_attention=false
      row cross-attn-only --set frm=off
      row neither --set frm=off --set cross_attention=false
      "$bin" compare --row full="$out/both" --row frm-only="$out/frm-only" \
        --row cross-attn-only="$out/cross-attn-only" --row neither="$out/neither" \
        $baselines --reference full --out "$out/table4"
      ;;
  esac
done
