#!/usr/bin/env bash
# VTFSA's Table I (DF and VTFSA with inputs I1, I2, I3), its D1 rows (DF and
# VTFSA on 50 taxel readings instead of tactile images) and Table III
# (fusion ablations: DF, VTFSA_noec, VTFSA_nosa, VTFSA) on simulated
# grasp-outcome episodes with whole objects held out: every row trained with
# the same K seeds on one fixed split (--split-seed), so `vitac compare`
# pairs them episode by episode.
#   scripts/tables-vtfsa.sh OUT [EPISODES] [EPOCHS] [SEEDS] [TABLES]
# TABLES: any of 1, d1, 3 (default "1 3"). Extra train flags via $TRAIN_FLAGS.
# Finished rows are kept: rerun to resume.
set -euo pipefail
# shellcheck disable=SC2086 # $split, $baselines and $TRAIN_FLAGS are lists of flags
out=${1:?usage: $0 OUT [EPISODES] [EPOCHS] [SEEDS] [TABLES]}
episodes=${2:-720}
epochs=${3:-15}
seeds=${4:-3}
tables=${5:-1 3}
bin=${VITAC:-target/debug/vitac}
mkdir -p "$out"
data="$out/grasp-outcome-$episodes"
[ -d "$data" ] || "$bin" --quiet simulate --preset grasp-outcome --episodes "$episodes" --seed 0 --out "$data"
# 24 objects: 4 for validation, 5 for test, 15 to train on.
split="--split held-out-objects --val-objects 4 --test-objects 5 --split-seed 0"

row() { # NAME, then train flags
  local name=$1; shift
  if [ -f "$out/$name/seed-$((seeds - 1))/test_predictions.json" ]; then
    return
  fi
  rm -rf "$out/$name"
  local start
  start=$(date +%s)
  "$bin" --quiet train --model vtfsa --data "$data" $split --epochs "$epochs" \
    --patience 0 --select val-macro-f1 --seeds "$seeds" ${TRAIN_FLAGS:-} "$@" \
    --out "$out/$name" | tee "$out/$name.log"
  echo "$name: $(( $(date +%s) - start )) s" | tee -a "$out/times.txt"
}

for b in force tactile-statistics hidden-truth; do
  [ -f "$out/$b/test_predictions.json" ] || "$bin" --quiet baseline --features "$b" \
    --model vtfsa --data "$data" $split --out "$out/$b"
done
baselines="--row force=$out/force --row tactile-statistics=$out/tactile-statistics --row hidden-truth=$out/hidden-truth"

for t in $tables; do
  case $t in
    1)
      for i in I1 I2 I3; do
        row "df-$i" --preset df --set inputs=$i
        row "vtfsa-$i" --preset small --set inputs=$i
      done
      "$bin" compare --row df-I1="$out/df-I1" --row df-I2="$out/df-I2" --row df-I3="$out/df-I3" \
        --row vtfsa-I1="$out/vtfsa-I1" --row vtfsa-I2="$out/vtfsa-I2" --row vtfsa-I3="$out/vtfsa-I3" \
        $baselines --reference vtfsa-I3 --out "$out/table1"
      ;;
    d1)
      if ! grep -q '"kind": *"taxel"' "$data/episodes/ep00000/meta.json"; then
        echo "$data has no taxel streams (simulated by an older vitac): remove it to simulate again" >&2
        exit 1
      fi
      row df-taxels --preset taxels --set fusion=direct
      row vtfsa-taxels --preset taxels
      "$bin" compare --row DF-taxels="$out/df-taxels" --row VTFSA-taxels="$out/vtfsa-taxels" \
        $baselines --reference VTFSA-taxels --out "$out/table1-d1"
      ;;
    3)
      row df-I3 --preset df --set inputs=I3
      row vtfsa-I3 --preset small --set inputs=I3
      row noec-I3 --preset small --set inputs=I3 --set fusion=separate-attention
      row nosa-I3 --preset small --set inputs=I3 --set fusion=slice-only
      "$bin" compare --row DF="$out/df-I3" --row VTFSA_noec="$out/noec-I3" \
        --row VTFSA_nosa="$out/nosa-I3" --row VTFSA="$out/vtfsa-I3" \
        $baselines --reference VTFSA --out "$out/table3"
      ;;
  esac
done
