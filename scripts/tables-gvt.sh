#!/usr/bin/env bash
# GVT-Transformer's Table 4 on simulated slip-taxel windows (GVT, its
# ablations, MulT and the adapted early fusion) and Table 2 on slip-gelsight
# (early fusion against GVT), whole objects held out: every row trained
# with the same K seeds on one fixed split (--split-seed), so `vitac
# compare` pairs them window by window, with the slip class's precision,
# recall and F1.
#   scripts/tables-gvt.sh OUT [EPISODES] [EPOCHS] [SEEDS] [TABLES] [PRESET]
# TABLES: any of 4, 2 (default "4 2"); PRESET: small (default), or d1 / d0
# for the paper's sizes (Table 4 uses d1's recipe, Table 2 d0's). $STRIDE
# sets the windows' stride in seconds (the presets': 0.05 for small and d1,
# 0.1 for d0); extra train flags via $TRAIN_FLAGS. Finished rows are kept:
# rerun to resume.
set -euo pipefail
# shellcheck disable=SC2086 # $split and $TRAIN_FLAGS are lists of flags
out=${1:?usage: $0 OUT [EPISODES] [EPOCHS] [SEEDS] [TABLES] [PRESET]}
episodes=${2:-600}
epochs=${3:-10}
seeds=${4:-3}
tables=${5:-4 2}
preset=${6:-small}
bin=${VITAC:-target/debug/vitac}
mkdir -p "$out"
# 15 objects: 3 for validation, 3 for test, 9 to train on.
split="--split held-out-objects --val-objects 3 --test-objects 3 --split-seed 0"

data_of() { # PRESET -> its simulated folder
  local d="$out/$1-$episodes"
  [ -d "$d" ] || "$bin" --quiet simulate --preset "$1" --episodes "$episodes" --seed 0 --out "$d" >&2
  echo "$d"
}

row() { # NAME DATA MODEL, then train flags
  local name=$1 data=$2 model=$3; shift 3
  if [ -n "${STRIDE:-}" ]; then
    # MulT and early fusion keep GVT's task fields under `inputs`.
    case $model in
      gvt) set -- "$@" --set "stride_s=$STRIDE" ;;
      *) set -- "$@" --set "inputs.stride_s=$STRIDE" ;;
    esac
  fi
  if [ -f "$out/$name/seed-$((seeds - 1))/test_predictions.json" ]; then
    return
  fi
  rm -rf "$out/$name"
  local start
  start=$(date +%s)
  "$bin" --quiet train --model "$model" --data "$data" $split --epochs "$epochs" \
    --patience 0 --seeds "$seeds" ${TRAIN_FLAGS:-} "$@" --out "$out/$name" | tee "$out/$name.log"
  echo "$name: $(( $(date +%s) - start )) s" | tee -a "$out/times.txt"
}

for t in $tables; do
  case $t in
    4)
      data=$(data_of slip-taxel)
      p=$preset; [ "$p" = d0 ] && p=d1
      row gvt "$data" gvt --preset "$p"
      row vision-only "$data" gvt --preset "$p" --set modality=vision
      row tactile-only "$data" gvt --preset "$p" --set modality=tactile
      row no-specific "$data" gvt --preset "$p" --set modal_specific=false
      row no-cross "$data" gvt --preset "$p" --set cross_modal=false
      row mult "$data" mult --preset "$p"
      row early-fusion "$data" early-fusion --preset "$p"
      "$bin" compare --row GVT="$out/gvt" --row vision-only="$out/vision-only" \
        --row tactile-only="$out/tactile-only" --row no-modal-specific="$out/no-specific" \
        --row no-cross-modal="$out/no-cross" --row MulT="$out/mult" \
        --row early-fusion="$out/early-fusion" --reference GVT --class slip --by object \
        --out "$out/table4"
      ;;
    2)
      data=$(data_of slip-gelsight)
      p=$preset; [ "$p" = d1 ] && p=d0
      # GelSight images as the tactile input (small reads taxels; d0 images).
      row gvt-gelsight "$data" gvt --preset "$p" --set tactile_format=images
      row early-fusion-gelsight "$data" early-fusion --preset "$p" \
        --set inputs.tactile_format=images
      "$bin" compare --row GVT="$out/gvt-gelsight" --row early-fusion="$out/early-fusion-gelsight" \
        --reference GVT --class slip --out "$out/table2"
      ;;
  esac
done
