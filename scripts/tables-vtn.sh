#!/usr/bin/env bash
# VTN's Table 2 (tactile only, vision only, fusion), Table 3 (accuracy by
# occlusion: none, 1/3, 2/3, from the same runs) and Table 4 (filtering x
# adaptive dropout) on the simulated `material` set, with the paper's
# within-object split (every object in every part), K seeds on one split.
# Runs with quality judgers train them first, then copy their CNNs into the
# recognition branches and train those with the judgers frozen.
#   scripts/tables-vtn.sh OUT [EPISODES] [JUDGER_EPOCHS] [EPOCHS] [SEEDS] [TABLES]
# TABLES: any of 2, 4 (default "2 4"; Table 3 comes with 2). Finished rows are kept.
# SET=bottle runs them on the `bottle` set (GelSight gripper: the `gelsight`
# preset; no filtering rows and no LSTM row, as there is no force series).
set -euo pipefail
# shellcheck disable=SC2086 # $split, $p, $lstm and $TRAIN_FLAGS are lists of flags
out=${1:?usage: $0 OUT [EPISODES] [JUDGER_EPOCHS] [EPOCHS] [SEEDS] [TABLES]}
episodes=${2:-540}
judger_epochs=${3:-15}
epochs=${4:-25}
seeds=${5:-3}
tables=${6:-2 4}
bin=${VITAC:-target/debug/vitac}
mkdir -p "$out"
set_name=${SET:-material}
data="$out/$set_name-$episodes"
[ -d "$data" ] || "$bin" --quiet simulate --preset "$set_name" --episodes "$episodes" --seed 0 --out "$data"
preset=paper
[ "$set_name" = bottle ] && preset=gelsight
split="--split within-object --split-seed 0"
copy="vision_judger.cnn>vision_branch+tactile_judger.cnn>tactile_branch"
# LR=1e-3 OPTIMIZER=adamw trains with the engine's AdamW (the paper's SGD
# at 1e-2 needs far more epochs than two cores give a table).
lr=${LR:-1e-2}
optimizer="--optimizer ${OPTIMIZER:-sgd}"
staged="$optimizer --stage $judger_epochs,$lr,frozen=recognition --stage $epochs,$lr,frozen=judgers,copy=$copy"

row() { # NAME, then train flags
  local name=$1; shift
  if [ -f "$out/$name/seed-$((seeds - 1))/test_predictions.json" ]; then
    return
  fi
  rm -rf "$out/$name"
  local start p="--preset $preset"
  for a in "$@"; do [ "$a" = --preset ] && p=""; done
  start=$(date +%s)
  "$bin" --quiet train --model vtn $p --data "$data" $split --patience 0 --seeds "$seeds" \
    ${TRAIN_FLAGS:-} "$@" --out "$out/$name" | tee "$out/$name.log"
  echo "$name: $(( $(date +%s) - start )) s" | tee -a "$out/times.txt"
}
single="$optimizer --lr $lr --epochs $((judger_epochs + epochs))"

for t in $tables; do
  case $t in
    2)
      row fusion $staged
      row tactile-only --set modality=tactile $single
      row vision-only --set modality=vision $single
      lstm=""
      if [ "$set_name" = material ]; then
        row lstm --preset lstm $single
        lstm="--row lstm=$out/lstm"
      fi
      for head in object hardness; do
        "$bin" compare --head $head --row fusion="$out/fusion" --row tactile-only="$out/tactile-only" \
          --row vision-only="$out/vision-only" $lstm --reference fusion \
          --by vision_quality --by tactile_quality --out "$out/table2-$head"
      done
      ;;
    4)
      row fusion $staged
      row no-dropout --set adaptive_dropout=false $single
      if [ "$set_name" = bottle ]; then
        # GelSight images are not filtered: the dropout half of the table only.
        for head in object hardness; do
          "$bin" compare --head $head --row dropout="$out/fusion" --row no-dropout="$out/no-dropout" \
            --reference dropout --by vision_quality --out "$out/table4-$head"
        done
        continue
      fi
      row no-filter --set filter=false $staged
      row neither --set filter=false --set adaptive_dropout=false $single
      for head in object hardness; do
        "$bin" compare --head $head --row filter+dropout="$out/fusion" --row dropout-only="$out/no-filter" \
          --row filter-only="$out/no-dropout" --row neither="$out/neither" --reference filter+dropout \
          --by vision_quality --by tactile_quality --out "$out/table4-$head"
      done
      ;;
  esac
done
