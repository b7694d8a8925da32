#!/usr/bin/env bash
# The Calandra et al. 2017 HDF5 layout end to end, without the original
# files: simulated grasp-outcome episodes are written as "Feeling of
# Success" files (crates/vitac-data/examples/calandra_from_dataset.rs),
# imported with `vitac import --layout calandra`, inspected, and VTFSA is
# trained on the import and on the simulated folder, same seed and split.
#   scripts/example-calandra.sh OUT [EPISODES] [EPOCHS]
set -euo pipefail
# shellcheck disable=SC2086 # $split is a list of flags
out=${1:?usage: $0 OUT [EPISODES] [EPOCHS]}
episodes=${2:-720}
epochs=${3:-15}
bin=${VITAC:-target/debug/vitac}
mkdir -p "$out"
sim="$out/grasp-outcome-$episodes"
[ -d "$sim" ] || "$bin" --quiet simulate --preset grasp-outcome --episodes "$episodes" --seed 0 --out "$sim"
h5="$out/calandra_sim_000.h5"
[ -f "$h5" ] || cargo run -q -p vitac-data --example calandra_from_dataset -- "$sim" "$h5"
rm -rf "$out/imported"
"$bin" --quiet import --layout calandra "$h5" --out "$out/imported"
"$bin" inspect "$out/imported"
# 24 objects: 4 for validation, 5 for test, 15 to train on (as tables-vtfsa.sh).
split="--split held-out-objects --val-objects 4 --test-objects 5 --split-seed 0"
for d in imported "$(basename "$sim")"; do
  rm -rf "$out/run-$d"
  "$bin" --quiet train --model vtfsa --data "$out/$d" $split --epochs "$epochs" \
    --patience 0 --select val-macro-f1 --seed 0 --out "$out/run-$d" | tee "$out/run-$d.log"
done
