"""vitac against its PyTorch mirrors, interleaved, on this machine.

For every (model, preset) pair below: `vitac bench --model M --preset P` and the
mirror's `--bench --threads T`, back to back, in ROUNDS rounds, so drift of the
machine's speed hits both sides of a round alike. Prints one markdown table
(batch-1 p50, train step at batch 8, and the ratios the performance issue asks
for: vitac's p50 over PyTorch's, vitac's training samples/s over PyTorch's) and
writes every raw figure to --json. Run it on an otherwise idle machine.

    PY=/tmp/torch-venv/bin/python
    $PY scripts/torch/side_by_side.py --vitac target/debug/vitac --rounds 2 --json out/bench.json
    $PY scripts/torch/side_by_side.py --only str-cmfnet:small,gvt:d1
"""

import argparse
import json
import os
import re
import statistics
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))

# (vitac model, preset, mirror script, extra mirror arguments)
PAIRS = [
    ("str-cmfnet", "small", "strcmfnet_torch.py", []),
    ("str-cmfnet", "paper", "strcmfnet_torch.py", []),
    ("gvt", "d1", "gvt_torch.py", []),
    ("gvt", "d0", "gvt_torch.py", []),
    ("mult", "d1", "slip_baselines_torch.py", ["--model", "mult"]),
    ("mult", "d0", "slip_baselines_torch.py", ["--model", "mult"]),
    ("early-fusion", "d1", "slip_baselines_torch.py", ["--model", "early-fusion"]),
    ("timesformer", "small", "timesformer_torch.py", []),
    ("vivit", "small", "vivit_torch.py", []),
    ("vivit", "paper", "vivit_torch.py", []),
    ("vtfsa", "small", "vtfsa_torch.py", []),
    ("vtfsa", "paper", "vtfsa_torch.py", []),
    ("cnn-lstm", "grasp-state", "cnn_lstm_torch.py", []),
    ("vtn", "paper", "vtn_torch.py", []),
]


def run(cmd, env=None):
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-2000:]}")
    return p.stdout


def vitac_bench(exe, model, preset, threads):
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    out = run([exe, "bench", "--model", model, "--preset", preset], env)
    p50 = re.search(r"latency batch 1\s+p50 ([0-9.]+) ms", out)
    step = re.search(r"train step b=8\s+([0-9.]+) ms", out)
    params = re.search(r"parameters\s+(\d+)", out)
    if not (p50 and step and params):
        raise RuntimeError(f"unexpected `vitac bench` output:\n{out}")
    return dict(b1_p50_ms=float(p50.group(1)), train_b8_ms=float(step.group(1)),
                params=int(params.group(1)))


def torch_bench(py, script, preset, extra, threads):
    out = run([py, os.path.join(HERE, script), "--preset", preset, "--bench",
               "--threads", str(threads), *extra])
    last = [line for line in out.splitlines() if line.startswith("{")][-1]
    j = json.loads(last)
    return dict(b1_p50_ms=j["b1_p50_ms"], train_b8_ms=j["train_b8_ms"], params=j.get("params"),
                busy_before=j.get("busy_before"))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--vitac", default="target/debug/vitac")
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--only", default="", help="comma-separated model:preset pairs")
    ap.add_argument("--json", default=None, help="write every raw figure here")
    args = ap.parse_args()
    only = {tuple(s.split(":")) for s in args.only.split(",") if s}
    pairs = [p for p in PAIRS if not only or (p[0], p[1]) in only]
    if not pairs:
        sys.exit(f"--only {args.only}: no such pair (known: "
                 + ", ".join(f"{m}:{p}" for m, p, _, _ in PAIRS) + ")")
    raw = []
    for model, preset, script, extra in pairs:
        for r in range(args.rounds):
            v = vitac_bench(args.vitac, model, preset, args.threads)
            t = torch_bench(args.python, script, preset, extra, args.threads)
            raw.append(dict(model=model, preset=preset, round=r, vitac=v, torch=t))
            print(f"{model} {preset} round {r}: vitac {v['b1_p50_ms']:.2f} ms / "
                  f"{v['train_b8_ms']:.1f} ms, torch {t['b1_p50_ms']:.2f} ms / "
                  f"{t['train_b8_ms']:.1f} ms", file=sys.stderr, flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(raw, f, indent=1)
    print("| model, preset | params (vitac = mirror) | b1 p50 vitac | PyTorch | ratio (target <= 0.8) "
          "| train step b=8 vitac | PyTorch | samples/s vs PyTorch (target >= 1) |")
    print("|---|---|---|---|---|---|---|---|")
    for model, preset, _, _ in pairs:
        rows = [x for x in raw if x["model"] == model and x["preset"] == preset]
        fmt = lambda k, side, d: " / ".join(f"{x[side][k]:.{d}f}" for x in rows)  # noqa: E731
        ratio = [x["vitac"]["b1_p50_ms"] / x["torch"]["b1_p50_ms"] for x in rows]
        speed = [x["torch"]["train_b8_ms"] / x["vitac"]["train_b8_ms"] for x in rows]
        same = all(x["vitac"]["params"] == x["torch"]["params"] for x in rows)
        print(f"| {model} {preset} | {rows[0]['vitac']['params']:,}{'' if same else ' (differ!)'} "
              f"| {fmt('b1_p50_ms', 'vitac', 2)} ms | {fmt('b1_p50_ms', 'torch', 2)} ms "
              f"| {statistics.median(ratio):.2f} | {fmt('train_b8_ms', 'vitac', 0)} ms "
              f"| {fmt('train_b8_ms', 'torch', 0)} ms | {statistics.median(speed):.2f} |")


if __name__ == "__main__":
    main()
