#!/usr/bin/env bash
# A worked example of `vitac import`: lays simulated `material` episodes out
# the way a lab records them (one folder per object and trial, PNG frames
# with a timestamp file, the force sensors as .npy with theirs, a labels CSV
# written by hand from the annotations), imports that folder, inspects it
# and trains VTN on it.
#   scripts/example-import.sh OUT [EPISODES] [EPOCHS]
# Needs python3 (standard library only) for the lay-out step.
set -euo pipefail
out=${1:?usage: $0 OUT [EPISODES] [EPOCHS]}
episodes=${2:-108}
epochs=${3:-20}
bin=${VITAC:-target/debug/vitac}
mkdir -p "$out"
[ -d "$out/simulated" ] || "$bin" --quiet simulate --preset material --episodes "$episodes" --seed 0 --out "$out/simulated"

rm -rf "$out/recordings"
python3 - "$out/simulated" "$out/recordings" <<'EOF'
import json, os, shutil, sys
src, dst = sys.argv[1], sys.argv[2]
info = json.load(open(os.path.join(src, "dataset.json")))
rows = ["trial,hardness,vision_quality,grasp_start,grasp_end,hold_start,hold_end"]
for ep in info["episodes"]:
    e = os.path.join(src, "episodes", ep)
    meta = json.load(open(os.path.join(e, "meta.json")))
    trial = os.path.join(dst, meta["object"]["name"], ep)
    os.makedirs(trial)
    shutil.copytree(os.path.join(e, "camera"), os.path.join(trial, "camera"))
    for f in ["camera.t.csv", "force_array.npy", "force_array.t.csv"]:
        shutil.copy(os.path.join(e, f), trial)
    phases = {p["phase"]: p for p in meta["phases"]}
    rows.append(",".join(str(v) for v in [
        f'{meta["object"]["name"]}/{ep}', meta["object"]["hardness"],
        meta["labels"]["quality"]["vision"], phases["grasp"]["start"], phases["grasp"]["end"],
        phases["hold"]["start"], phases["hold"]["end"]]))
open(os.path.join(dst, "labels.csv"), "w").write("\n".join(rows) + "\n")
EOF
cat > "$out/recordings/vitac-layout.toml" <<'EOF'
name = "material-as-recorded"
levels = ["object", "trial"]
time_origin = "recorded"
notes = { rig = "simulated three-finger hand, laid out as recordings" }

[[streams]]
name = "camera"
kind = "rgb"
sensor = "rgb-camera"
path = "camera"
timestamps = "camera.t.csv"
rate_hz = 60.0   # one key frame a trial: the rate cannot be read off the times

[[streams]]
name = "force_array"
kind = "force_array"
sensor = "fsr-10"
path = "force_array.npy"
timestamps = "force_array.t.csv"
units = "V"
calibration = "voltage divider V = 3.3 F / (F + F_half)"

[labels]
file = "labels.csv"
EOF

rm -rf "$out/imported" "$out/run"
"$bin" import --layout trials "$out/recordings" --out "$out/imported"
"$bin" inspect "$out/imported"
"$bin" --quiet train --model vtn --data "$out/imported" --split within-object \
  --optimizer adamw --lr 1e-3 --epochs "$epochs" --out "$out/run"
