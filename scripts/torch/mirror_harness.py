"""The harness the PyTorch mirrors share: the command line, machine facts, the bench's
timing protocol (bench.rs), safetensors and export loading, `--set` parsing, the
parameter / probe / FLOPs / bench report lines and the final JSON line. Each model file
keeps its model, presets, config handling and model-specific tests."""
import json
import math
import os
import platform
import statistics
import struct
import sys
import time

import torch


def _close(a, b):
    return (a - b).abs().max().item()


def cpu_name():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_busy(seconds=1.0):
    """Fraction of all CPUs busy (user+nice+system+irq+softirq+steal) over `seconds`,
    while this script sleeps: other load that would disturb the timings."""
    def read():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:9]]
        return sum(v), v[3] + v[4]  # total, idle + iowait
    try:
        t0, i0 = read()
        time.sleep(seconds)
        t1, i1 = read()
        return round(1.0 - (i1 - i0) / max(t1 - t0, 1), 3)
    except (OSError, ValueError):
        return None


def pct(sorted_t, q):  # bench.rs: t[round((n - 1) q)]
    return sorted_t[int(math.floor((len(sorted_t) - 1) * q + 0.5))]


def bench_protocol(args, build, inputs, infer, loss_of, params=None, compile=True):
    """bench.rs's protocol. Inference at batch 1: `build()` after torch.manual_seed(0),
    eval, inference mode, `infer(model, x)` (with a host read), args.warmup untimed runs,
    then args.runs timed ones (p50, p99 = sorted[round((n - 1) q)]); with args.compile a
    torch.compile'd model, eager runs interleaved. Training step at batch 8: a fresh
    `build()` after torch.manual_seed(0), train mode, `loss_of(model, x)` + backward +
    AdamW (burn AdamWConfig::new().with_weight_decay(0.01): lr 1e-4, betas (0.9, 0.999),
    eps 1e-5), first step discarded, median = sorted[n / 2]. `params(model)`: what AdamW
    updates (default all parameters). compile=False: no compile path, no "compile" field."""
    torch.manual_seed(0)
    model = build().eval()
    x1 = inputs(1)
    fwd, compile_info = model, None
    if compile and args.compile:
        t0 = time.perf_counter()
        try:
            fwd = torch.compile(model, mode=getattr(args, "compile_mode", None))
            with torch.inference_mode():
                infer(fwd, x1)
            compile_info = {"ok": True, "compile_s": round(time.perf_counter() - t0, 1)}
        except Exception as e:  # report, fall back to eager
            compile_info = {"ok": False, "error": f"{type(e).__name__}: {str(e)[:300]}"}
            print(f"torch.compile failed, timing eager instead: {compile_info['error']}",
                  file=sys.stderr)
            fwd = model
    # With a compiled model, eager runs alternate with the compiled ones, so both
    # see the same machine (a concurrent build, say).
    variants = [fwd, model] if fwd is not model else [model]
    times = [[] for _ in variants]
    with torch.inference_mode():
        for _ in range(args.warmup):
            for f in variants:
                infer(f, x1)
        for _ in range(max(args.runs, 1)):
            for f, ts in zip(variants, times):
                s = time.perf_counter()
                infer(f, x1)
                ts.append(time.perf_counter() - s)
    for ts in times:
        ts.sort()
    ts = times[0]
    eager = {}
    if len(times) > 1:
        eager = {"b1_eager_p50_ms": round(1e3 * pct(times[1], 0.5), 3),
                 "b1_eager_p99_ms": round(1e3 * pct(times[1], 0.99), 3)}

    torch.manual_seed(0)
    tm = build().train()
    opt = torch.optim.AdamW(params(tm) if params else tm.parameters(), lr=1e-4,
                            betas=(0.9, 0.999), eps=1e-5, weight_decay=0.01)
    xb = inputs(8)
    steps = []
    for i in range(max(args.train_steps, 1) + 1):
        s = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss = loss_of(tm, xb)
        loss.backward()
        opt.step()
        loss.item()
        if i > 0:  # the first step is discarded, as in bench.rs
            steps.append(time.perf_counter() - s)
    steps.sort()
    r = {
        "b1_p50_ms": round(1e3 * pct(ts, 0.5), 3),
        "b1_p99_ms": round(1e3 * pct(ts, 0.99), 3),
        "b1_mean_ms": round(1e3 * statistics.fmean(ts), 3),
        "runs": len(ts),
        "train_b8_ms": round(1e3 * steps[len(steps) // 2], 2),  # bench.rs: steps[len / 2]
        "train_steps": len(steps),
        "train_samples_per_s": round(8.0 / steps[len(steps) // 2], 2),
    }
    if compile:
        r.update({"compile": compile_info, **eager})
    return r


# ----------------------------------------------------------------------------
# The command line and report every mirror's main() shares.
# ----------------------------------------------------------------------------
SET_HELP = "a config field (value JSON or a string), as `vitac train --set`"
SET_HELP_DOTTED = ("a config field (value JSON or a string; dotted keys reach nested fields), "
                   "as `vitac train --set`")
TOL_HELP = "largest |logit difference| --probe accepts (exit status 1 above)"
FIRST = ["preset", "params", "gflops", "b1_p50_ms", "b1_p99_ms", "train_b8_ms"]


def add_args(ap, choices, default, set_help=SET_HELP, tol_help=TOL_HELP, threads_help=None,
             compile=True, compile_mode_help=None, compile_mode=True, after=None):
    """--preset/--set/--weights/--probe/--tol/--threads/--bench/--runs/--warmup/
    --train-steps[/--compile[/--compile-mode]]/--no-flops/--json-only/--selftest;
    `after[name](ap)` adds a mirror's own options right after option `name`."""
    after = after or {}

    def add(name, *a, **k):
        ap.add_argument(name, *a, **k)
        if name in after:
            after[name](ap)

    add("--preset", choices=choices, default=default)
    add("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    add("--weights", help="a `vitac export --safetensors` file: build the model "
        "from its vitac.config and load its weights (strict)")
    add("--probe", help="a `vitac export --probe` file: compare logits")
    add("--tol", type=float, default=1e-4, help=tol_help)
    add("--threads", type=int, default=None, help=threads_help)
    add("--bench", action="store_true", help="time inference and training")
    add("--runs", type=int, default=100)
    add("--warmup", type=int, default=10)
    add("--train-steps", type=int, default=20)
    if compile:
        add("--compile", action="store_true", help="torch.compile the inference model")
        if compile_mode:
            add("--compile-mode", default=None, help=compile_mode_help)
    add("--no-flops", action="store_true")
    add("--json-only", action="store_true")
    add("--selftest", action="store_true", help="run ports of the Rust unit tests and exit")


def set_threads(args):
    if args.threads:
        torch.set_num_threads(args.threads)
        torch.set_num_interop_threads(1)


def quiet_log(args):
    return (lambda *a, **k: None) if args.json_only else print


def log_params(log, params, proj, label, file_values, trainable=None):
    """The `parameters N (vitac: ...) (values in FILE: ...)` line; 1 where the file holds
    other than `params` values, else 0."""
    log(f"parameters {params:,}" + (f" (vitac: {proj:,}; difference {params - proj:+,})"
                                    if proj else "")
        + (f" (values in {label}: {file_values:,}; difference {params - file_values:+,})"
           if file_values is not None else "")
        + (f"; of them trainable {trainable:,}"
           if trainable is not None and trainable != params else ""))
    return 1 if file_values is not None and file_values != params else 0


def probe_line(probe, head, diff, mag, shape, tol, extra=""):
    return (f"probe {os.path.basename(probe)}: logits.{head} {shape}, max |logit "
            f"difference| {diff:.3e}, largest |logit| {mag:.4f} (relative "
            f"{diff / max(mag, 1e-30):.2e})" + extra
            + ("" if diff <= tol else f"  ABOVE --tol {tol:g}"))


def check_busy(out):
    busy = machine_busy()
    out["busy_before"] = busy
    if busy is not None and busy > 0.15:
        print(f"warning: the CPUs were {100 * busy:.0f}% busy before timing (other load); "
              "timings are disturbed", file=sys.stderr)


def log_bench(log, r, tag="", compiled=True, eager=True):
    log(f"latency batch 1   p50 {r['b1_p50_ms']:.2f} ms, p99 {r['b1_p99_ms']:.2f} ms "
        f"({r['runs']} runs){tag}"
        + (f"{' [compiled]' if r['compile'] and r['compile'].get('ok') else ''}"
           if compiled else ""))
    if eager and "b1_eager_p50_ms" in r:
        log(f"  eager, interleaved: p50 {r['b1_eager_p50_ms']:.2f} ms, "
            f"p99 {r['b1_eager_p99_ms']:.2f} ms")
    log(f"train step b=8    {r['train_b8_ms']:.1f} ms ({r['train_samples_per_s']:.1f} "
        f"samples/s, median of {r['train_steps']})")


def finish(out, rc, attention=None, first=FIRST):
    """The machine facts, the one JSON line (`first` fields first), exit status rc."""
    out.update({"threads": torch.get_num_threads(),
                **({"attention": attention} if attention is not None else {}),
                "torch": torch.__version__, "cpu": cpu_name(),
                "loadavg_1m": round(os.getloadavg()[0], 2)})
    print(json.dumps({**{k: out.get(k) for k in first},
                      **{k: v for k, v in out.items() if k not in first}}))
    sys.exit(rc)


def parse_set(s):
    """One `--set KEY=VALUE`: (KEY, VALUE as JSON, else the string)."""
    if "=" not in s:
        raise ValueError(f"--set {s!r}: expected KEY=VALUE")
    k, v = s.split("=", 1)
    try:
        v = json.loads(v)
    except json.JSONDecodeError:
        pass
    return k, v


def count_flops(model, x, call=lambda m, x: m(x)):
    """FLOPs torch counts for one eval forward `call(model, x)`, no autograd."""
    from torch.utils.flop_counter import FlopCounterMode
    model.eval()
    fc = FlopCounterMode(display=False)
    with torch.no_grad(), fc:
        call(model, x)
    return fc.get_total_flops()


def report_flops(args, log, out, formula, count, digits=4):
    """gflops_vitac_formula, and unless --no-flops the FLOPs `count()` counts (gflops)."""
    out["gflops_vitac_formula"] = round(formula / 1e9, digits)
    if not args.no_flops:
        total = count()
        out["gflops"] = round(total / 1e9, digits)
        log(f"GFLOPs / forward, batch 1: counted {total / 1e9:.{digits}f}, vitac formula "
            f"{out['gflops_vitac_formula']:.{digits}f}")
    else:
        out["gflops"] = None


# ----------------------------------------------------------------------------
# safetensors (the format is a little-endian u64 header size, a JSON header,
# raw data; read and written here so that torch is the only dependency)
# ----------------------------------------------------------------------------
ST_DTYPES = {"F32": torch.float32, "F64": torch.float64, "F16": torch.float16,
             "BF16": torch.bfloat16, "I64": torch.int64, "I32": torch.int32,
             "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8, "BOOL": torch.bool}


def read_safetensors(path):
    """-> ({name: tensor}, metadata dict)."""
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    meta = header.pop("__metadata__", {}) or {}
    base = 8 + n
    out = {}
    for name, info in header.items():
        start, end = info["data_offsets"]
        dt = ST_DTYPES[info["dtype"]]
        buf = bytearray(data[base + start:base + end])
        t = torch.frombuffer(buf, dtype=dt) if buf else torch.empty(0, dtype=dt)
        out[name] = t.reshape(info["shape"]).clone()
    return out, meta


def write_safetensors(path, tensors, metadata=None):
    """{name: float32 tensor} -> a safetensors file (for the self-test round trip)."""
    header, blobs, off = {}, [], 0
    for name in sorted(tensors):
        b = tensors[name].detach().to(torch.float32).contiguous().numpy().tobytes()
        header[name] = {"dtype": "F32", "shape": list(tensors[name].shape),
                        "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    if metadata:
        header["__metadata__"] = metadata
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def load_export(path, name, normalise, build, default=None):
    """A `vitac export` file of model `name` (a file without vitac.model counts as
    `default`) -> (config, model with its weights, strict load, {name: tensor})."""
    tensors, meta = read_safetensors(path)
    if meta.get("vitac.model", default) != name:
        raise ValueError(f"{path}: model {meta.get('vitac.model')!r}, not {name}")
    if "vitac.config" not in meta:
        raise ValueError(f"{path}: no vitac.config metadata (not a `vitac export` file?)")
    c = normalise(json.loads(meta["vitac.config"]))
    model = build(c)
    # The export's names are the torch module paths (module attributes = Rust fields);
    # strict: every tensor of the file and every parameter / buffer of the model.
    model.load_state_dict(tensors, strict=True)
    return c, model, tensors


def set_fields(c, sets, fields, what):
    """`--set key=value` (value JSON, else a string), applied in order to a copy of the
    flat config c; a key not in `fields` is an error (not a `what` field)."""
    c = dict(c)
    for s in sets:
        k, v = parse_set(s)
        if k not in fields:
            raise ValueError(f"--set {k}: not a {what} field")
        c[k] = v
    return c


def check_weights_args(ap, args):
    """--probe needs --weights; --set does not apply to --weights."""
    if args.probe and not args.weights:
        ap.error("--probe needs --weights (the export the probe was written with)")
    if args.weights and args.set:
        ap.error("--set does not apply to --weights (the file holds the config)")
