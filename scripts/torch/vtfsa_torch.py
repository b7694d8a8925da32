#!/usr/bin/env python3
"""VTFSA exactly as vitac builds it, in PyTorch: a mirror to check and time against.

Mirrors crates/vitac-models/src/models/vtfsa.rs and the ResNet encoder of
crates/vitac-models/src/nn/resnet.rs (Burn 0.22): the same parameter names (the Rust
struct fields, which `vitac export` writes), shapes and count, the same operator
sequence (slice concatenation, SAGAN-style self-attention in query chunks within
`attention_budget_mib`, no 1/sqrt(d) scaling, gamma * attended + x), the same inputs
and the timing protocol of `vitac bench`.

This file also holds what the VTFSA, CNN+LSTM and VTN mirrors share
(cnn_lstm_torch.py and vtn_torch.py import it): the Burn BatchNorm port for conv maps
(`BurnBatchNorm2d`), `last_step`, the generic export / probe / bench / CLI harness.
Helpers common to every mirror come from strcmfnet_torch.py.

Usage (a venv outside the repo with `pip install torch numpy`; nothing else):
  python vtfsa_torch.py --preset small                    # layout, params, FLOPs
  python vtfsa_torch.py --preset micro --set fusion=direct --set inputs=I1
  python vtfsa_torch.py --weights RUN.safetensors --probe PROBE.safetensors
  python vtfsa_torch.py --preset small --bench --threads 2
  python vtfsa_torch.py --selftest                        # ports of the Rust unit tests
Options: --set KEY=VALUE (a config field, value JSON or a string, dotted keys reach
  nested fields, as `vitac train --set`; repeatable), --weights FILE (a `vitac export
  RUN --safetensors FILE`: the model is built from the file's `vitac.config`
  metadata), --probe FILE (the `--probe` file of the same export: its inputs, masks
  included, run through the loaded model in eval mode, logits compared with
  `logits.<head>` for every head; exit status 1 above --tol, default 1e-4, or if the
  parameter counts differ), --runs N, --warmup N, --train-steps N, --compile,
  --no-flops, --json-only, --threads N.
The last line printed is one JSON object:
  {"preset", "params", "gflops", "b1_p50_ms", "b1_p99_ms", "train_b8_ms", ...}
  gflops = FLOPs counted by torch.utils.flop_counter (matmuls and convolutions, 2
  per multiply-add) on one batch-1 forward; gflops_vitac_formula = the port of
  VtfsaConfig::flops(), which `vitac bench` prints (every convolution, the attention's
  projections, scores and weighted sum, the head: the two agree for every preset).

Inputs, as the Rust forward receives them (what a probe holds): `vision` [B, 2, 3, H,
W] (before, during) in [0, 1]; `tactile` [B, 2, 3, n H_t, W_t] (tactile streams
stacked along the height) or, with `tactile: taxels`, readings [B, L, C] (already
standardised by the engine) with `tactile.mask` [B, L] (1 = real reading; padding
at the end).

Timing protocol (bench.rs): batch 1, eval, no autograd, logits read back each run,
p50 / p99 = sorted[round((n - 1) q)]; training: fresh model in train mode
(BatchNorm on batch statistics), batch 8, labels i % classes per head,
cross-entropy summed over heads, backward, AdamW(lr 1e-4, betas 0.9 / 0.999, eps
1e-5, weight decay 0.01), first step discarded, median = sorted[n / 2]. Nothing is
frozen in the bench's step (bench.rs builds the model with init_model); frozen
parts (VtfsaPart: `encoders`, `fusion`, the paper's staged schedule: no gradient,
BatchNorm on its running statistics) are mirrored by `Vtfsa.freeze([...])` and used
by the self-test. A preset (not an export) is built as `vitac bench` builds it, after
fit_to_data on bench.rs's synthetic facts (taxels: 8 channels a reading; the
simulator's two 4x4x3 arrays give 96). Inputs U(0, 1) (bench.rs random_batch),
taxel series of 8 channels (bench.rs synthetic_facts) with all-ones masks.

Not bit-identical with the Rust model: random initial values (another RNG; same
distributions not guaranteed either: Burn's default initialisers differ from
torch's, which matters only to --bench, not to an export check) and float rounding
(the same operations in another order inside the kernels).
"""
import argparse
import copy
import json
import os
import sys
from collections import OrderedDict

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from mirror_harness import (  # noqa: E402,F401
    SET_HELP_DOTTED, add_args, bench_protocol, check_busy, check_weights_args, _close,
    count_flops, finish, load_export, log_bench, log_params, parse_set, probe_line, quiet_log,
    report_flops, set_threads)
from strcmfnet_torch import (  # noqa: E402
    BurnBatchNorm, count_params, read_safetensors, write_safetensors)


# ----------------------------------------------------------------------------
# Shared: Burn pieces, config helpers, the export / probe / bench / CLI harness.
# ----------------------------------------------------------------------------
class BurnBatchNorm2d(BurnBatchNorm):
    """burn::nn::BatchNorm on conv maps [B, C, H, W]: in training the batch's mean and
    BIASED variance over (B, H, W) normalise and update the running statistics
    (momentum 0.1); in eval (and while frozen) the running statistics; eps 1e-5.
    Names weight / bias / running_mean / running_var, as `vitac export` writes them."""

    def forward(self, x):
        if self.training:
            mean = x.mean((0, 2, 3))
            var = (x - mean.reshape(1, -1, 1, 1)).pow(2).mean((0, 2, 3))
            with torch.no_grad():
                self.running_mean.mul_(1.0 - self.momentum).add_(mean.detach() * self.momentum)
                self.running_var.mul_(1.0 - self.momentum).add_(var.detach() * self.momentum)
        else:
            mean, var = self.running_mean, self.running_var
        shape = (1, -1, 1, 1)
        return ((x - mean.reshape(shape)) / torch.sqrt(var.reshape(shape) + self.eps)
                * self.weight.reshape(shape) + self.bias.reshape(shape))


def last_step(x, mask=None):
    """nn/sequence.rs last_step: each sample's last real step, x [B, L, d], mask [B, L]
    (1 real, 0 padding at the end) -> [B, d]: the step where the mask steps down."""
    b, l, d = x.shape
    if l == 1:
        return x.reshape(b, d)
    if mask is None:
        return x[:, l - 1]
    nxt = torch.cat([mask[:, 1:], mask.new_zeros(b, 1)], 1)
    pick = (mask * (1.0 - nxt)).reshape(b, l, 1)
    return (x * pick).sum(1)


def set_path(c, key, value):
    """`--set a.b=v`: dotted keys reach nested fields (serde maps)."""
    parts = key.split(".")
    node = c
    for p in parts[:-1]:
        if not isinstance(node, dict) or p not in node:
            raise ValueError(f"--set {key}: no field {p!r}")
        node[p] = copy.deepcopy(node[p])
        node = node[p]
    if not isinstance(node, dict) or parts[-1] not in node:
        raise ValueError(f"--set {key}: not a field")
    node[parts[-1]] = value


def parse_sets(c, sets):
    c = copy.deepcopy(c)
    for s in sets:
        k, v = parse_set(s)
        set_path(c, k, v)
    return c


def check_fields(c, known, what):
    extra = [k for k in c if k not in known]
    missing = [k for k in known if k not in c]
    if missing or extra:
        raise ValueError(f"{what} config: missing fields {missing}, unknown fields {extra}")


def check_enum(c, k, allowed):
    if c[k] not in allowed:
        raise ValueError(f"config: {k} = {c[k]!r}, expected one of {allowed}")


class Spec:
    """What the harness needs of a mirror: name (vitac.model), presets, normalise(c),
    validate(c) -> None or message, fit(c) (fit_to_data on bench.rs's synthetic facts,
    applied to presets, not to exports), build(c) -> module whose forward(dict of inputs)
    returns an OrderedDict head -> logits, inputs(c, b, gen) -> dict (as a probe names
    them), heads(c) -> [(head, classes)], flops(c) (the Rust formula), describe(c, m),
    selftest(), project_params (preset -> Burn's num_params, from exports)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def model_from_export(spec, path):
    """A `vitac export` file -> (config, model with its weights, strict load)."""
    return load_export(path, spec.name, spec.normalise, spec.build)


def run_probe(spec, model, path):
    """A `vitac export --probe` file's inputs (masks included) through `model` (eval, no
    grad) -> {head: (max |logit difference|, max |probe logit|, shape)}."""
    tensors, _ = read_safetensors(path)
    inputs = {k: v for k, v in tensors.items() if not k.startswith("logits.")}
    refs = OrderedDict((k[len("logits."):], v) for k, v in tensors.items()
                       if k.startswith("logits."))
    model.eval()
    with torch.no_grad():
        out = model(inputs)
    if set(out) != set(refs):
        raise ValueError(f"{path}: heads {list(refs)}, the mirror gives {list(out)}")
    res = OrderedDict()
    for head, ref in refs.items():
        got = out[head]
        assert tuple(got.shape) == tuple(ref.shape), (head, got.shape, ref.shape)
        res[head] = ((got - ref).abs().max().item(), ref.abs().max().item(), tuple(ref.shape))
    return res


def bench_labels(spec, c, b):
    """bench.rs: labels i % classes, per head."""
    return {h: torch.tensor([i % max(k, 1) for i in range(b)]) for h, k in spec.heads(c)}


def bench(spec, c, args):
    # Training step: CE summed over heads, AdamW on the trainable parameters.
    ys = bench_labels(spec, c, 8)

    def run(f, x):
        for v in f(x).values():  # host read of every head, as bench.rs's host_logits
            v.numpy()

    def loss_of(m, x):
        out = m(x)
        return sum(F.cross_entropy(out[h], ys[h]) for h in out)

    return bench_protocol(args, lambda: spec.build(c), lambda b: spec.inputs(c, b), run,
                          loss_of, params=lambda m: [p for p in m.parameters()
                                                     if p.requires_grad])


def main_for(spec, doc):
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    add_args(ap, sorted(spec.presets), spec.default_preset, set_help=SET_HELP_DOTTED,
             compile_mode=False)
    args = ap.parse_args()
    set_threads(args)
    if args.selftest:
        spec.selftest()
        return
    check_weights_args(ap, args)
    torch.manual_seed(0)
    log = quiet_log(args)
    if args.weights:
        c, model, tensors = model_from_export(spec, args.weights)
        label = os.path.basename(args.weights)
        file_values = sum(t.numel() for t in tensors.values())
    else:
        c = spec.normalise(parse_sets(spec.presets[args.preset], args.set))
        c = spec.fit(c)  # fit_to_data on bench.rs's synthetic facts, as `vitac bench`
        model = spec.build(c)
        label = args.preset
        file_values = None
    params = count_params(model)
    out = {"preset": label, "params": params}
    if not args.json_only:
        spec.describe(c, model)
    proj = spec.project_params.get(label) if not args.set else None
    trainable = sum(p.numel() for p in model.parameters())
    rc = log_params(log, params, proj, label, file_values, trainable)
    if args.probe:
        worst, mag_all = 0.0, 0.0
        for head, (diff, mag, shape) in run_probe(spec, model, args.probe).items():
            log(probe_line(args.probe, head, diff, mag, shape, args.tol))
            worst, mag_all = max(worst, diff), max(mag_all, mag)
            out[f"probe_max_abs_diff.{head}"] = diff
            if diff > args.tol:
                rc = 1
        out["probe_max_abs_diff"] = worst
        out["probe_max_abs_logit"] = mag_all
    with torch.no_grad():
        o = model.eval()(spec.inputs(c, 2))
    shapes = {h: tuple(v.shape) for h, v in o.items()}
    want = {h: (2, k) for h, k in spec.heads(c)}
    assert shapes == want, (shapes, want)
    log("forward ok: " + ", ".join(f"logits.{h} {s}" for h, s in shapes.items()))
    report_flops(args, log, out, spec.flops(c), lambda: count_flops(model, spec.inputs(c, 1)))
    if args.bench:
        check_busy(out)
        r = bench(spec, c, args)
        out.update(r)
        log_bench(log, r, eager=False)
    finish(out, rc)


# ----------------------------------------------------------------------------
# ResNet (nn/resnet.rs): torchvision's field names, convolutions without bias.
# ----------------------------------------------------------------------------
def resnet_out_channels(rc):
    return rc["width"] << max(len(rc["blocks"]) - 1, 0)


def resnet_out_grid(rc, hw):
    """(height, width) -> output grid: the stem and the pool halve it (rounding up), so
    does every stage after the first."""
    h, w = hw
    for _ in range(2 + max(len(rc["blocks"]) - 1, 0)):
        h, w = (h + 1) // 2, (w + 1) // 2
    return h, w


def resnet_flops(rc, hw):
    """Port of ResNetConfig::flops (multiply-adds x 2 of one image)."""
    def conv(cin, cout, k, g):
        return 2.0 * cin * cout * k * k * g[0] * g[1]
    g = ((hw[0] + 1) // 2, (hw[1] + 1) // 2)
    f = conv(3, rc["width"], 7, g)
    g = ((g[0] + 1) // 2, (g[1] + 1) // 2)
    cin = rc["width"]
    for s, n in enumerate(rc["blocks"]):
        cout = rc["width"] << s
        if s > 0:
            g = ((g[0] + 1) // 2, (g[1] + 1) // 2)
        for b in range(n):
            i = cin if b == 0 else cout
            f += conv(i, cout, 3, g) + conv(cout, cout, 3, g)
            if b == 0 and (s > 0 or cin != cout):
                f += conv(cin, cout, 1, g)
        cin = cout
    return f


def resnet_validate(rc):
    if rc["width"] == 0 or not rc["blocks"] or 0 in rc["blocks"]:
        return ("a ResNet needs a positive width and at least one block per stage, found "
                f"width {rc['width']} and blocks {rc['blocks']}")
    return None


def conv_nobias(cin, cout, k, stride):
    """resnet.rs conv: k x k, no bias, padding k / 2."""
    return nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False)


class Downsample(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv = conv_nobias(cin, cout, 1, stride)
        self.bn = BurnBatchNorm2d(cout)


class BasicBlock(nn.Module):
    """relu(bn2(conv2(relu(bn1(conv1 x)))) + shortcut), shortcut = downsample(x) where
    the width or the grid changes."""

    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = conv_nobias(cin, cout, 3, stride)
        self.bn1 = BurnBatchNorm2d(cout)
        self.conv2 = conv_nobias(cout, cout, 3, 1)
        self.bn2 = BurnBatchNorm2d(cout)
        self.downsample = Downsample(cin, cout, stride) if stride != 1 or cin != cout else None

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        shortcut = (self.downsample.bn(self.downsample.conv(x))
                    if self.downsample is not None else x)
        return F.relu(y + shortcut)


class ResStage(nn.Module):
    def __init__(self, blocks):
        super().__init__()
        self.blocks = nn.ModuleList(blocks)


class ResNet(nn.Module):
    """7x7 stride-2 stem (no bias), BatchNorm, ReLU, 3x3 stride-2 max pool (padding 1),
    stages of basic blocks, stage s of width * 2^s channels (stride 2 after the first)."""

    def __init__(self, rc):
        super().__init__()
        w = rc["width"]
        self.conv1 = conv_nobias(3, w, 7, 2)
        self.bn1 = BurnBatchNorm2d(w)
        self.pool = nn.MaxPool2d(3, stride=2, padding=1)
        stages, cin = [], w
        for s, n in enumerate(rc["blocks"]):
            cout = w << s
            stride = 1 if s == 0 else 2
            stages.append(ResStage([BasicBlock(cin, cout, stride) if b == 0
                                    else BasicBlock(cout, cout, 1) for b in range(n)]))
            cin = cout
        self.stages = nn.ModuleList(stages)

    def forward(self, images):  # [B, 3, H, W] -> [B, C, H', W']
        x = self.pool(F.relu(self.bn1(self.conv1(images))))
        for stage in self.stages:
            for block in stage.blocks:
                x = block(x)
        return x


# ----------------------------------------------------------------------------
# Configuration: VtfsaConfig, its serde names and defaults. Sizes are (w, h).
# ----------------------------------------------------------------------------
RESNET18 = {"width": 64, "blocks": [2, 2, 2, 2]}
# VtfsaConfig::paper(): 224 x 224, ResNet-18 encoders, C_F = 1024, keys of 32, FC(1024,
# 256), I3.
PAPER = dict(
    inputs="I3", difference="signed",
    vision_size=(224, 224), tactile_size=(224, 224),
    vision_encoder=RESNET18, tactile_encoder=RESNET18,
    tactile="images", taxel_readings=50, taxel_channels=512, taxel_width=0,
    fusion="slice-attention", key_channels=32, attention_budget_mib=256,
    head_hidden=256, head_activation=True, attention_maps=False,
    lr=1e-3, batch_size=32,
)
SERDE_DEFAULTS = dict(tactile="images", taxel_readings=50, taxel_channels=128, taxel_width=0,
                      attention_maps=False)
_SMALL_ENC = {"width": 16, "blocks": [2, 2, 2, 2]}
SMALL = dict(PAPER, vision_size=(128, 96), tactile_size=(128, 96),
             vision_encoder=_SMALL_ENC, tactile_encoder=_SMALL_ENC, taxel_channels=128,
             key_channels=16, head_hidden=64, batch_size=16)
_MICRO_ENC = {"width": 4, "blocks": [1, 1, 1]}
MICRO = dict(PAPER, vision_size=(32, 24), tactile_size=(32, 24),
             vision_encoder=_MICRO_ENC, tactile_encoder=_MICRO_ENC, taxel_channels=16,
             key_channels=4, head_hidden=8, batch_size=8)
PRESETS = {
    "small": SMALL,
    "paper": PAPER,
    "df": dict(SMALL, fusion="direct"),
    "paper-df": dict(PAPER, fusion="direct"),
    "taxels": dict(SMALL, tactile="taxels"),
    "micro": MICRO,
}
# Burn's num_params (`vitac export` of 1-epoch runs of the current layout).
PROJECT_PARAMS = {"micro": 12_987, "small": 1_499_587, "df": 1_425_570, "paper": 23_750_339,
                  "paper-df": 22_635_138}
# ... and of variants (preset, --set switches, taxel_width as the data set it: the
# simulator's two 4x4x3 taxel arrays give 96 channels).
VARIANT_PARAMS = [
    ("micro", dict(fusion="direct"), 11_666),
    ("micro", dict(fusion="separate-attention", inputs="I2"), 12_484),
    ("micro", dict(fusion="slice-only", head_activation=False), 11_666),
    ("micro", dict(inputs="I1", difference="clipped", key_channels=3), 12_921),
    ("micro", dict(tactile="taxels", taxel_width=96), 15_055),
    ("micro", dict(tactile="taxels", fusion="direct", taxel_readings=20, taxel_width=96), 13_734),
    ("taxels", dict(taxel_width=96), 1_029_203),
    ("micro", dict(vision_encoder={"width": 6, "blocks": [1, 1]}, tactile_size=(40, 30)), 10_749),
]
FUSIONS = ("slice-attention", "direct", "separate-attention", "slice-only")


def normalise_config(c):
    c = copy.deepcopy(dict(c))
    c.pop("model", None)
    for k, v in SERDE_DEFAULTS.items():
        c.setdefault(k, v)
    check_fields(c, PAPER, "vtfsa")
    for k in ("vision_size", "tactile_size"):
        c[k] = tuple(int(x) for x in c[k])
    for k in ("vision_encoder", "tactile_encoder"):
        check_fields(c[k], RESNET18, k)
        c[k] = {"width": int(c[k]["width"]), "blocks": [int(b) for b in c[k]["blocks"]]}
    check_enum(c, "inputs", ("I1", "I2", "I3"))
    check_enum(c, "difference", ("signed", "clipped"))
    check_enum(c, "tactile", ("images", "taxels"))
    check_enum(c, "fusion", FUSIONS)
    return c


def validate(c):
    """Port of VtfsaConfig::validate: None, or the Rust message."""
    for k in ("vision_encoder", "tactile_encoder"):
        e = resnet_validate(c[k])
        if e:
            return e
    if c["key_channels"] == 0 or c["head_hidden"] == 0:
        return "key_channels and head_hidden must be positive"
    if c["tactile"] == "taxels" and (c["taxel_readings"] == 0 or c["taxel_channels"] == 0):
        return "taxel_readings and taxel_channels must be positive"
    if c["attention_budget_mib"] == 0:
        return "attention_budget_mib must be positive"
    for what in ("vision_size", "tactile_size"):
        w, h = c[what]
        if w == 0 or h == 0:
            return f"{what} ({w}, {h}) must be positive"
    return None


def subtracts(c):
    """(vision, tactile) are difference images (section V.B)."""
    return {"I1": (True, True), "I2": (True, False), "I3": (False, True)}[c["inputs"]]


def tactile_channels(c):
    return (resnet_out_channels(c["tactile_encoder"]) if c["tactile"] == "images"
            else c["taxel_channels"])


def fused_channels(c):
    return resnet_out_channels(c["vision_encoder"]) + tactile_channels(c)


def grids(c):
    """((H_V, W_V), (H_T, W_T)) of one camera image and one tactile stream (1 x 1 taxels)."""
    def hw(s):
        return (s[1], s[0])
    tac = (resnet_out_grid(c["tactile_encoder"], hw(c["tactile_size"]))
           if c["tactile"] == "images" else (1, 1))
    return resnet_out_grid(c["vision_encoder"], hw(c["vision_size"])), tac


def positions(c):
    (hv, wv), (ht, wt) = grids(c)
    return hv * wv * ht * wt


TAXEL_DILATIONS = (1, 2, 4, 8, 16)


def taxel_flops(c):
    l, w = float(c["taxel_readings"]), float(c["taxel_channels"])
    first = float(max(c["taxel_width"], 1))
    return 2.0 * 3.0 * l * w * (first + w * (len(TAXEL_DILATIONS) - 1))


def vitac_flops(c):
    """Port of VtfsaConfig::flops (one tactile stream)."""
    def hw(s):
        return (s[1], s[0])
    tac = (resnet_flops(c["tactile_encoder"], hw(c["tactile_size"])) if c["tactile"] == "images"
           else taxel_flops(c))
    encoders = resnet_flops(c["vision_encoder"], hw(c["vision_size"])) + tac
    (hv, wv), (ht, wt) = grids(c)
    cv, ct = float(resnet_out_channels(c["vision_encoder"])), float(tactile_channels(c))
    k = float(c["key_channels"])

    def attention(n, ch):
        return 2.0 * n * ch * (2.0 * k + ch) + 2.0 * n * n * (k + ch)
    nv, nt = float(hv * wv), float(ht * wt)
    cf = cv + ct
    fusion = {"slice-attention": lambda: attention(nv * nt, cf),
              "separate-attention": lambda: attention(nv, cv) + attention(nt, ct)}.get(
        c["fusion"], lambda: 0.0)()
    head = 2.0 * (cf * c["head_hidden"] + c["head_hidden"] * 2.0)
    return encoders + fusion + head


# ----------------------------------------------------------------------------
# Blocks (vtfsa.rs)
# ----------------------------------------------------------------------------
class TaxelEncoder(nn.Module):
    """Causal 1-D convolutions (kernel 3, dilations 1, 2, 4, 8, 16, left padding 2 d
    zeros, ReLU between); the last real reading's feature -> a 1 x 1 map."""

    def __init__(self, c):
        super().__init__()
        width = c["taxel_channels"]
        self.convs = nn.ModuleList(
            [nn.Conv1d(max(c["taxel_width"], 1) if i == 0 else width, width, 3, dilation=d)
             for i, d in enumerate(TAXEL_DILATIONS)])

    def forward(self, readings, mask=None):  # [B, L, C], [B, L] -> [B, width, 1, 1]
        x = readings.transpose(1, 2)
        for i, (conv, d) in enumerate(zip(self.convs, TAXEL_DILATIONS)):
            b, ch, l = x.shape
            x = conv(torch.cat([x.new_zeros(b, ch, 2 * d), x], 2))
            if i + 1 < len(self.convs):
                x = F.relu(x)
        b, w, _ = x.shape
        return last_step(x.transpose(1, 2), mask).reshape(b, w, 1, 1)


class SelfAttention2d(nn.Module):
    """y = gamma * softmax(Q K^T) V + x over tokens [B, N, C] (no 1/sqrt(d)), gamma a
    learned scalar starting at 0; scores in chunks of queries within budget_bytes."""

    def __init__(self, channels, key_channels, budget_mib):
        super().__init__()
        self.query = nn.Linear(channels, key_channels)
        self.key = nn.Linear(channels, key_channels)
        self.value = nn.Linear(channels, channels)
        self.gamma = nn.Parameter(torch.zeros(1))
        self.budget_bytes = budget_mib << 20

    def chunk_rows(self, b, n):
        return min(max(self.budget_bytes // max(b * n * 4, 1), 1), max(n, 1))

    def attend_chunked(self, q, k, v, keep_weights=False):
        b, n, _ = q.shape
        rows = self.chunk_rows(b, n)
        keys = k.transpose(1, 2)
        outs, maps = [], []
        for start in range(0, n, rows):
            length = min(rows, n - start)
            w = torch.softmax(q.narrow(1, start, length).matmul(keys), 2)
            outs.append(w.matmul(v))
            if keep_weights:
                maps.append(w)
        weights = torch.cat(maps, 1).reshape(b, 1, n, n) if keep_weights else None
        return torch.cat(outs, 1), weights

    def forward(self, x, keep_weights=False):
        attended, weights = self.attend_chunked(self.query(x), self.key(x), self.value(x),
                                                keep_weights)
        return attended * self.gamma.reshape(1, 1, 1) + x, weights


def slice_concat(vis, tac):
    """eq. 4-5: [B, C_V, H_V, W_V], [B, C_T, H_T, W_T] -> [B, C_V + C_T, H_V H_T, W_V W_T];
    row i, column j: visual (i / H_T, j / W_T), tactile (i % H_T, j % W_T)."""
    b, cv, hv, wv = vis.shape
    _, ct, ht, wt = tac.shape
    v = vis.reshape(b, cv, hv, 1, wv, 1).expand(b, cv, hv, ht, wv, wt).reshape(
        b, cv, hv * ht, wv * wt)
    t = tac.reshape(b, ct, 1, ht, 1, wt).expand(b, ct, hv, ht, wv, wt).reshape(
        b, ct, hv * ht, wv * wt)
    return torch.cat([v, t], 1)


def tokens(m):  # [B, C, H, W] -> [B, H W, C]
    b, c, h, w = m.shape
    return m.reshape(b, c, h * w).transpose(1, 2)


def untokens(t, h, w):
    b, _, c = t.shape
    return t.transpose(1, 2).reshape(b, c, h, w)


def split_slices(y, cv, vgrid, tgrid):
    """Fig. 8: slice attention output [B, L, C_V + C_T] -> visual channels averaged over
    tactile cells [B, C_V, h_v, w_v], tactile over visual cells [B, C_T, h_t, w_t]."""
    (hv, wv), (ht, wt) = vgrid, tgrid
    b, _, c = y.shape
    vision = (y[:, :, :cv].reshape(b, hv, ht, wv, wt, cv).mean(2, keepdim=True)
              .mean(4, keepdim=True).reshape(b, hv, wv, cv).permute(0, 3, 1, 2))
    ct = c - cv
    tactile = (y[:, :, cv:].reshape(b, hv, ht, wv, wt, ct).mean(1, keepdim=True)
               .mean(3, keepdim=True).reshape(b, ht, wt, ct).permute(0, 3, 1, 2))
    return vision, tactile


# ----------------------------------------------------------------------------
# The model (vtfsa.rs Vtfsa::new / forward_inner)
# ----------------------------------------------------------------------------
class Vtfsa(nn.Module):
    def __init__(self, c):
        super().__init__()
        c = normalise_config(c)
        err = validate(c)
        if err:
            raise ValueError(f"invalid vtfsa configuration: {err}")
        self.c = c
        cv = resnet_out_channels(c["vision_encoder"])
        ct = tactile_channels(c)
        cf = cv + ct

        def attn(ch):
            return SelfAttention2d(ch, c["key_channels"], c["attention_budget_mib"])
        self.vision_encoder = ResNet(c["vision_encoder"])
        self.tactile_encoder = ResNet(c["tactile_encoder"]) if c["tactile"] == "images" else None
        self.taxel_encoder = TaxelEncoder(c) if c["tactile"] == "taxels" else None
        self.attention = nn.ModuleList(
            {"slice-attention": [attn(cf)], "separate-attention": [attn(cv), attn(ct)]}.get(
                c["fusion"], []))
        self.fc1 = nn.Linear(cf, c["head_hidden"])
        self.fc2 = nn.Linear(c["head_hidden"], 2)
        self.frozen = set()

    # Frozen parts (VtfsaPart): no gradient, BatchNorm on its running statistics.
    PARTS = {"encoders": ("vision_encoder", "tactile_encoder", "taxel_encoder"),
             "fusion": ("attention", "fc1", "fc2")}

    def freeze(self, parts):
        self.frozen = set(parts)
        for part, names in self.PARTS.items():
            for n in names:
                m = getattr(self, n)
                if m is not None:
                    for p in m.parameters():
                        p.requires_grad_(part not in self.frozen)
        return self.train(self.training)

    def train(self, mode=True):
        super().train(mode)
        for part in self.frozen:
            for n in self.PARTS[part]:
                if getattr(self, n) is not None:
                    getattr(self, n).eval()
        return self

    def image(self, moments, subtract):
        """[B, 2, 3, H, W] (before, during) -> "during", or during - before."""
        during = moments[:, 1]
        if not subtract:
            return during
        diff = during - moments[:, 0]
        return diff.clamp_min(0.0) if self.c["difference"] == "clipped" else diff

    def maps(self, x):
        sv, st = subtracts(self.c)
        vis = self.image(x["vision"], sv)
        if self.tactile_encoder is not None:
            h = self.c["tactile_size"][1]
            assert x["tactile"].shape[3] % h == 0, \
                f"tactile {tuple(x['tactile'].shape)}: a height of whole {h}-row streams"
            tac = self.tactile_encoder(self.image(x["tactile"], st))
        else:
            assert x["tactile"].shape[2] == self.c["taxel_width"], \
                f"tactile {tuple(x['tactile'].shape)}: {self.c['taxel_width']} channels a reading"
            tac = self.taxel_encoder(x["tactile"], x.get("tactile.mask"))
        return self.vision_encoder(vis), tac

    def fuse(self, vis, tac, keep=False):
        """-> (pooled [B, C_F], attention weights, Fig. 8 feature maps)."""
        def pool(t):
            return t.mean(1)
        fusion = self.c["fusion"]
        maps, feats = [], {}
        if fusion == "direct":
            return torch.cat([pool(tokens(vis)), pool(tokens(tac))], 1), maps, feats
        if fusion == "slice-only":
            return pool(tokens(slice_concat(vis, tac))), maps, feats
        if fusion == "slice-attention":
            y, w = self.attention[0](tokens(slice_concat(vis, tac)), keep)
            if keep:
                maps.append(w)
                feats["vision"], feats["tactile"] = split_slices(
                    y, vis.shape[1], vis.shape[2:], tac.shape[2:])
            return pool(y), maps, feats
        yv, wv = self.attention[0](tokens(vis), keep)
        yt, wt = self.attention[1](tokens(tac), keep)
        if keep:
            maps += [wv, wt]
            feats["vision"] = untokens(yv, *vis.shape[2:])
            feats["tactile"] = untokens(yt, *tac.shape[2:])
        return torch.cat([pool(yv), pool(yt)], 1), maps, feats

    def head(self, fused):
        h = self.fc1(fused)
        if self.c["head_activation"]:
            h = F.relu(h)
        return self.fc2(h)

    def forward(self, x):
        """x: {"vision", "tactile"[, "tactile.mask"]} -> {"outcome": logits [B, 2]}."""
        vis, tac = self.maps(x)
        fused, _, _ = self.fuse(vis, tac, self.c["attention_maps"])
        return OrderedDict(outcome=self.head(fused))


def random_inputs(c, b, gen=None):
    """bench.rs random_batch: every input U(0, 1); taxel series [B, 50, taxel_width or 8]
    with an all-ones mask."""
    (vw, vh), (tw, th) = c["vision_size"], c["tactile_size"]
    x = {"vision": torch.rand(b, 2, 3, vh, vw, generator=gen)}
    if c["tactile"] == "images":
        x["tactile"] = torch.rand(b, 2, 3, th, tw, generator=gen)
    else:
        x["tactile"] = torch.rand(b, c["taxel_readings"], c["taxel_width"] or 8, generator=gen)
        x["tactile.mask"] = torch.ones(b, c["taxel_readings"])
    return x


def fit_synthetic(c):
    """VtfsaConfig::fit_to_data on bench.rs's synthetic_facts (what `vitac bench` builds):
    taxel series of 8 channels."""
    c = dict(c)
    if c["tactile"] == "taxels":
        c["taxel_width"] = 8
    return c


def describe(c, model):
    (hv, wv), (ht, wt) = grids(c)
    cv, ct = resnet_out_channels(c["vision_encoder"]), tactile_channels(c)
    print(f"VTFSA (vitac layout): inputs {c['inputs']} (difference {c['difference']}), camera "
          f"{c['vision_size'][0]}x{c['vision_size'][1]}, tactile "
          + (f"{c['tactile_size'][0]}x{c['tactile_size'][1]} images" if c["tactile"] == "images"
             else f"taxels ({c['taxel_readings']} readings x {c['taxel_width']}, causal conv "
                  f"{c['taxel_channels']})"))
    print(f"  encoders: vision ResNet width {c['vision_encoder']['width']} blocks "
          f"{c['vision_encoder']['blocks']} -> {cv} x {hv} x {wv}"
          + (f"; tactile width {c['tactile_encoder']['width']} blocks "
             f"{c['tactile_encoder']['blocks']} -> {ct} x {ht} x {wt}"
             if c["tactile"] == "images" else f"; taxels -> {ct} x 1 x 1"))
    print(f"  fusion {c['fusion']}: N = {positions(c)} positions, C_F = {cv + ct}, keys "
          f"{c['key_channels']}, budget {c['attention_budget_mib']} MiB; head FC({cv + ct}, "
          f"{c['head_hidden']}){' ReLU' if c['head_activation'] else ''} FC(., 2)")


# ----------------------------------------------------------------------------
# Self-test: ports of the Rust unit tests (vtfsa.rs, resnet.rs)
# ----------------------------------------------------------------------------
def selftest():
    torch.manual_seed(0)
    micro = normalise_config(MICRO)
    # resnet.rs resnet18_maps_224_to_512_by_7x7_and_counts_its_flops
    assert resnet_out_channels(RESNET18) == 512 and resnet_out_grid(RESNET18, (224, 224)) == (7, 7)
    gmac = resnet_flops(RESNET18, (224, 224)) / 2e9
    assert abs(gmac - 1.81) < 0.03, gmac
    small_rn = {"width": 8, "blocks": [1, 1, 1]}
    with torch.no_grad():
        y = ResNet(small_rn).eval()(torch.rand(2, 3, 50, 37))
    assert tuple(y.shape) == (2, 32, 4, 3) and resnet_out_grid(small_rn, (50, 37)) == (4, 3)
    # vtfsa.rs flops_and_positions_follow_the_paper_at_7x7
    p = normalise_config(PAPER)
    assert grids(p) == ((7, 7), (7, 7)) and positions(p) == 2401 and fused_channels(p) == 1024
    attention = vitac_flops(p) - vitac_flops(normalise_config(PRESETS["paper-df"]))
    assert attention == 2.0 * (2401.0 ** 2 * 1056.0 + 2401.0 * 1024.0 * 1088.0)
    assert attention > vitac_flops(p) - attention
    assert grids(normalise_config(SMALL)) == ((3, 4), (3, 4))
    # vtfsa.rs slice_concatenation_..._in_the_pinned_order
    vis = torch.tensor([1.0, 2.0]).reshape(1, 1, 2, 1)
    tac = torch.tensor([10.0, 11.0, 20.0, 21.0]).reshape(1, 1, 2, 2)
    m = slice_concat(vis, tac)
    assert tuple(m.shape) == (1, 2, 4, 2)
    assert m.flatten().tolist() == [1.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0,
                                    10.0, 11.0, 20.0, 21.0, 10.0, 11.0, 20.0, 21.0]
    # vtfsa.rs fig8_split_undoes_the_slice_concatenation
    v, t = split_slices(tokens(slice_concat(vis, tac)), 1, (2, 1), (2, 2))
    assert torch.equal(v, vis) and torch.equal(t, tac)
    vis, tac = torch.randn(2, 2, 2, 3), torch.randn(2, 3, 4, 5)
    v, t = split_slices(tokens(slice_concat(vis, tac)), 2, (2, 3), (4, 5))
    assert _close(v, vis) < 1e-6 and _close(t, tac) < 1e-6
    with torch.no_grad():
        # vtfsa.rs with_gamma_zero_the_attention_block_is_the_identity
        a = SelfAttention2d(6, 2, 1)
        x = torch.randn(2, 9, 6)
        assert _close(a(x)[0], x) == 0.0
        a.gamma.fill_(1.0)
        assert _close(a(x)[0], x) > 1e-3
        # vtfsa.rs query_chunks_and_one_chunk_agree
        one = SelfAttention2d(8, 3, 64)
        one.gamma.fill_(1.0)
        b, n = 2, 25
        x = torch.randn(b, n, 8) * 2.0
        whole, w = one(x, True)
        assert one.chunk_rows(b, n) == n
        assert (w.sum(3) - 1).abs().max() < 1e-5
        for budget in (0, 200, 4 * b * n * 7):
            chunked = copy.deepcopy(one)
            chunked.budget_bytes = budget
            assert chunked.chunk_rows(b, n) < n
            y, none = chunked(x)
            assert none is None and _close(y, whole) < 1e-5, budget
        # vtfsa.rs slice_only_and_vtfsa_at_gamma_zero_equal_direct_fusion
        vt = Vtfsa(micro).eval()
        x = random_inputs(micro, 3)

        def shared(fusion):
            mm = Vtfsa(dict(micro, fusion=fusion)).eval()
            sd = {k: v for k, v in vt.state_dict().items() if not k.startswith("attention.")}
            mm.load_state_dict(sd, strict=True)
            return mm
        ref = shared("direct")(x)["outcome"]
        assert _close(shared("slice-only")(x)["outcome"], ref) < 1e-5
        assert _close(vt(x)["outcome"], ref) < 1e-5
        vt.attention[0].gamma.fill_(1.0)
        assert _close(vt(x)["outcome"], ref) > 1e-6
        # vtfsa.rs taxel_variant_sees_all_50_readings_and_ignores_padding
        c = dict(micro, tactile="taxels", taxel_width=6)
        assert grids(normalise_config(c))[1] == (1, 1)
        m = Vtfsa(c).eval()
        vision = random_inputs(micro, 1)["vision"]
        readings = torch.randn(1, 50, 6)

        def logits(r, mask=None):
            xx = {"vision": vision, "tactile": r}
            if mask is not None:
                xx["tactile.mask"] = mask
            return m(xx)["outcome"]
        ref = logits(readings)
        padded = torch.cat([readings, torch.full((1, 10, 6), 7.0)], 1)
        mask = (torch.arange(60) < 50).float().reshape(1, 60)
        assert _close(logits(padded, mask), ref) < 1e-5
        first = readings.clone()
        first[0, 0] = 5.0
        assert _close(logits(first), ref) > 1e-6
        # A batch of two, one padded further than the other: each its own last step.
        r2 = torch.randn(2, 40, 6)
        mask2 = torch.ones(2, 40)
        mask2[1, 25:] = 0.0
        both = m({"vision": vision.expand(2, -1, -1, -1, -1), "tactile": r2,
                  "tactile.mask": mask2})["outcome"]
        assert _close(both[1:], logits(r2[1:, :25])) < 1e-5
        assert _close(both[:1], logits(r2[:1])) < 1e-5
    # vtfsa.rs grad_cam_leaves_receive_the_gradient_of_a_linear_head
    c = dict(micro, fusion="direct", head_activation=False)
    m = Vtfsa(c).eval()
    vis, tac = m.maps(random_inputs(c, 1))
    vis, tac = vis.detach().requires_grad_(), tac.detach().requires_grad_()
    cls = 1
    m.head(m.fuse(vis, tac)[0])[:, cls].sum().backward()
    row = (m.fc2.weight @ m.fc1.weight)[cls]  # torch weights are [out, in]
    off = 0
    for mp in (vis, tac):
        _, ch, h, wd = mp.shape
        want = (row[off:off + ch] / (h * wd)).reshape(1, ch, 1, 1).expand_as(mp)
        assert _close(mp.grad, want) < 1e-6
        off += ch
    assert off == row.numel()
    # vtfsa.rs frozen_parts_and_their_batchnorm_statistics_do_not_change_in_a_step
    m = Vtfsa(micro)
    with torch.no_grad():
        m.attention[0].gamma.fill_(0.5)
    m.freeze(["encoders"]).train()
    before = {k: v.clone() for k, v in m.state_dict().items()}
    x = random_inputs(micro, 4)
    loss = F.cross_entropy(m(x)["outcome"], torch.tensor([0, 1, 1, 0]))
    loss.backward()
    opt = torch.optim.AdamW([p for p in m.parameters() if p.requires_grad], lr=1e-2,
                            weight_decay=0.1, eps=1e-5)
    opt.step()
    after = {k: v.clone() for k, v in m.state_dict().items()}
    frozen = trained = 0
    for k in before:
        if "encoder" in k:
            assert torch.equal(before[k], after[k]), f"{k} changed while frozen"
            frozen += 1
        elif not torch.equal(before[k], after[k]):
            trained += 1
    assert frozen > 20 and trained >= 5, (frozen, trained)
    m.freeze([]).train()
    with torch.no_grad():
        m(x)
    assert any(not torch.equal(after[k], v) for k, v in m.state_dict().items()
               if "encoder" in k), "unfreezing restores training-mode BatchNorm"
    # The Burn BatchNorm port on maps: biased variance over (B, H, W), momentum 0.1.
    bn = BurnBatchNorm2d(3).train()
    x = torch.randn(4, 3, 5, 6)
    y = bn(x)
    mu, var = x.mean((0, 2, 3)), x.var((0, 2, 3), unbiased=False)
    assert _close(y, (x - mu[:, None, None]) / torch.sqrt(var[:, None, None] + 1e-5)) < 1e-5
    assert _close(bn.running_var, 0.9 + 0.1 * var) < 1e-6
    # last_step (nn/sequence.rs): one step, no mask, ragged masks.
    xs = torch.randn(3, 4, 2)
    assert torch.equal(last_step(xs), xs[:, 3])
    mk = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.float32)
    assert _close(last_step(xs, mk), torch.stack([xs[0, 3], xs[1, 1], xs[2, 0]])) == 0.0
    # Every preset and switch builds, runs in train mode, and gets gradients.
    for name, pc in PRESETS.items():
        mm = Vtfsa(fit_synthetic(normalise_config(pc)))
        n = count_params(mm)
        assert name not in PROJECT_PARAMS or n == PROJECT_PARAMS[name], \
            f"{name}: {n:,} parameters, vitac {PROJECT_PARAMS[name]:,}"
    for preset, kw, n in VARIANT_PARAMS:
        got = count_params(Vtfsa(dict(normalise_config(PRESETS[preset]), **kw)))
        assert got == n, f"{preset} {kw}: {got:,} parameters, vitac {n:,}"
    for fusion in FUSIONS:
        for inputs in ("I1", "I2", "I3"):
            for tactile in ("images", "taxels"):
                c = dict(micro, fusion=fusion, inputs=inputs, tactile=tactile,
                         difference="clipped" if inputs == "I1" else "signed",
                         head_activation=fusion != "direct", taxel_width=3)
                m = Vtfsa(c).train()
                for a in m.attention:
                    with torch.no_grad():
                        a.gamma.fill_(0.3)
                x = random_inputs(normalise_config(c), 4)
                F.cross_entropy(m(x)["outcome"], torch.tensor([0, 1, 0, 1])).backward()
                missing = [k for k, p in m.named_parameters() if p.grad is None]
                assert not missing, (fusion, inputs, tactile, missing)
    # Clipped differences drop darkening; signed keep it.
    m = Vtfsa(dict(micro, inputs="I1", difference="clipped"))
    mom = torch.rand(1, 2, 3, 24, 32)
    assert m.image(mom, True).min() >= 0.0 and m.image(mom, False).equal(mom[:, 1])
    # Two tactile streams stacked along the height run through one encoder.
    with torch.no_grad():
        x = random_inputs(micro, 2)
        x["tactile"] = torch.cat([x["tactile"], x["tactile"]], 3)
        assert tuple(Vtfsa(micro).eval()(x)["outcome"].shape) == (2, 2)
    # safetensors round trip, strict names.
    import tempfile
    c = dict(micro, fusion="separate-attention")
    m = Vtfsa(c).eval()
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "m.safetensors")
        cfg = {"model": "vtfsa", **{k: (list(v) if isinstance(v, tuple) else v)
                                    for k, v in normalise_config(c).items()}}
        write_safetensors(path, m.state_dict(),
                          {"vitac.model": "vtfsa", "vitac.config": json.dumps(cfg)})
        c2, m2, _ = model_from_export(SPEC, path)
        assert c2 == normalise_config(c)
        x = random_inputs(c2, 2)
        with torch.no_grad():
            assert _close(m(x)["outcome"], m2.eval()(x)["outcome"]) == 0.0
        names = set(m.state_dict())
        assert "attention.1.gamma" in names and "vision_encoder.pool.weight" not in names
    print("selftest ok: ports of the vtfsa.rs / resnet.rs unit tests (slice concatenation, "
          "Fig. 8 split, gamma = 0, query chunks, slice-only = direct, taxel padding, Grad-CAM "
          "gradient, frozen parts, FLOPs), preset parameter counts, every switch, "
          "safetensors round trip")


SPEC = Spec(name="vtfsa", presets=PRESETS, default_preset="small", normalise=normalise_config,
            validate=validate, build=Vtfsa, fit=fit_synthetic, inputs=random_inputs,
            heads=lambda c: [("outcome", 2)], flops=vitac_flops, describe=describe,
            selftest=selftest, project_params=PROJECT_PARAMS)


if __name__ == "__main__":
    main_for(SPEC, __doc__)
