#!/usr/bin/env python3
"""MulT and adapted early fusion exactly as vitac builds them, in PyTorch: mirrors to check and time against.

Mirrors, module for module, crates/vitac-models/src/models/mult.rs (`--model mult`)
and crates/vitac-models/src/models/early_fusion.rs (`--model early-fusion`), at Burn
0.22: the same parameter shapes and names (so the same count, and `vitac export` files
load with load_state_dict(strict=True)), the same operator sequence, the same inputs,
and the timing protocol of `vitac bench` (crates/vitac/src/bench.rs).
What the two models take from models/gvt.rs and nn/ comes from gvt_torch.py beside
this file, the port of the same Rust code: GvtConfig (the task side, `inputs`:
presets d1 / d0 / small, serde names and defaults, `extracted`, `validate`, `flops`),
gvt.rs SelfBlock, nn/sequence.rs (FrameCnn, positions, last_step), nn/attention.rs
(MultiHeadAttention::forward_masked / forward_banded, key mask and band), nn/mlp.rs
(GELU feed-forward, from strcmfnet_torch.py). This file holds what MulT and early
fusion add: their configs, MultLayer, the two networks, `fit_to_data`, their inputs,
probes, reporting and unit tests.

Usage (a venv outside the repo with `pip install torch numpy`; nothing else):
  python slip_baselines_torch.py --model mult --preset d1        # layout, params, FLOPs
  python slip_baselines_torch.py --model early-fusion --preset d0 --set layers=2
  python slip_baselines_torch.py --weights RUN.safetensors --probe PROBE.safetensors
  python slip_baselines_torch.py --weights A.st --probe A.probe --short-probe B.probe
  python slip_baselines_torch.py --model mult --preset d1 --bench --threads 2
  python slip_baselines_torch.py --selftest                      # ports of the Rust unit tests
Options: --model mult|early-fusion (with --weights: read from the file's
  vitac.model), --preset d1|d0|small, --set KEY=VALUE (a config field, value JSON or a
  string, dotted keys reach `inputs.*`, as `vitac train --set`; repeatable),
  --taxel-channels N (taxel channels a preset is fitted to without data: 8, as
  `vitac bench`'s synthetic facts; MulT: tactile_width = N, early fusion: N /
  taxels_per_frame), --weights FILE (a `vitac export RUN --safetensors FILE`: the
  model is built from the file's `vitac.config` metadata, not from --preset),
  --probe FILE (the `--probe` file of the same export: its inputs, with their
  `<name>.mask`, run through the loaded model in eval mode and the logits compared
  with `logits.slip`; the same inputs are also run end-padded with garbage and masked,
  which must not move the logits; exit status 1 if a difference exceeds --tol,
  default 1e-4), --short-probe FILE (a probe of a run holding the same weights with
  shorter windows, e.g. `vitac train --init-from RUN --lr 0 --set
  inputs.vision_frames=3 ...`: a batch of the first probe's sample 0 at full length
  and this probe's sample 1 end-padded to the first probe's lengths, with masks, is
  compared with the two probes' Rust logits: unequal real lengths in one batch, MulT's
  band taken from each sample's real lengths), --runs / --warmup / --train-steps
  (bench), --no-flops, --json-only.
The last line printed is one JSON object:
  {"model", "preset", "params", "gflops", "b1_p50_ms", "b1_p99_ms", "train_b8_ms", ...}
  (with --probe also "probe_max_abs_diff", "probe_max_abs_logit",
  "padded_max_abs_diff", with --short-probe "short_max_abs_diff").
  gflops = FLOPs counted by torch.utils.flop_counter on one batch-1 forward (matmuls
  and convolutions, 2 per multiply-add); gflops_vitac_formula = the port of
  MultConfig::flops() / EarlyFusionConfig::flops(), which `vitac bench` prints.

Inputs, as the Rust forward receives them (`Inputs`; what a probe holds): `vision`
[B, Lv, 3, H, W] in [0, 1] (camera frames, (w, h) = inputs.vision_size), `tactile`
[B, Lt, C] (taxels: the engine's normalised series, C = tactile_width; early
fusion: the stacked series on the camera's steps, C = taxels_per_frame x
tactile_width) or [B, Lt, 3, H, W] (tactile images), and `vision.mask` /
`tactile.mask` [B, L] (1 real, 0 padding at the end) for the variable-length
inputs. MulT: the band of its attention mask is |Lv - Lt| of each sample's real
lengths (mask sums; the full length without a mask); padded keys get -1e9 on top.
Early fusion reads only the camera's mask. A missing input: MulT returns zeros, as
the Rust forward.

Timing protocol (bench.rs): inputs U(0, 1) of the task's shapes (bench.rs
random_batch: 8 taxel channels where the data would decide, masks of ones on
variable-length inputs), batch 1, eval (dropout off), no autograd, logits read back
each run, p50 / p99 = sorted[round((n - 1) q)]; training: fresh model in train mode,
batch 8, labels [0, 1, 0, 1, ...], cross-entropy (unweighted, as bench.rs), backward,
AdamW(lr 1e-4, betas 0.9 / 0.999, eps 1e-5, weight decay 0.01), first step
discarded, median = sorted[n / 2].

Checked (2-core machine, --threads 1) against 1-epoch runs of the current Rust models
(8-12 simulated episodes each), parameters Rust = mirror in every row:
  * tactile images (slip-gelsight; `vitac export --probe`): mult d0 (237,490; probe
    3.0e-7), d0 + inputs.vision_frames=5 (band lag 3; 3.6e-7) with a short probe of
    the same weights at 3 / 7 frames (lag 4 in the same batch; 3.6e-7), the same
    with attention_mask=false (4.8e-7; short 3.6e-7), small + tactile_format=images
    + memory_layers=2 (34,946; 4.8e-7); early-fusion d0 (160,130; 1.2e-7) with a
    short probe at 3 frames (1.2e-7), small + images + layers=2 (18,162; 1.2e-7).
  * taxels (slip-taxel): `vitac export --probe` cannot write a taxel probe for
    these models (it feeds 8 synthetic channels, the fitted width differs and
    check() refuses), so each run's test_predictions.json was recomputed instead
    (80 test windows, camera frames rewritten at vision_size so the resize is the
    identity, the engine's window / series / stacking / standardisation rebuilt,
    eval's zero-padded batches with masks; real lengths 1-5 camera frames against
    11 taxel samples), comparing l1 - l0 = log(p / (1 - p)): mult small (24,914;
    1.1e-6), small + attention_mask=false (9.5e-7), d1 (214,866 at 96 channels;
    1.7e-6), d1 + memory_layers=0, cross_layers=2, dim=24, heads=3, taxel_change
    (63,426; 8.2e-7); early-fusion small (21,682; 4.3e-7), d1 (157,026; 7.7e-7),
    small + taxels_per_frame=2, taxel_change=false, fc_hidden=8 (12,010; 2.4e-7).
  Every check failed as it should with the masks dropped (0.2-0.4) or MulT's band
  taken from padded rather than real lengths (2e-2).

Not bit-identical with the Rust model (none of it changes shapes, counts or FLOPs):
  * Random initial values differ (other RNG); the distributions are Burn's
    defaults (Kaiming-uniform bound 1/sqrt(fan_in) for Linear / Conv2d weights and
    biases, LayerNorm 1 / 0): MulT and early fusion use no Xavier layer of gvt.rs.
  * GELU: torch's exact erf; vitac's nn/gelu.rs is within 3e-7 |x| of it.
  * Float rounding: the same operations in another order inside the kernels.
"""
import argparse
import copy
import json
import math
import os
import sys

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from mirror_harness import (  # noqa: E402
    FIRST, add_args, bench_protocol, check_busy, count_flops, finish, log_bench, log_params,
    parse_set, quiet_log, report_flops, set_threads)
from strcmfnet_torch import read_safetensors, write_safetensors  # noqa: E402
import gvt_torch as gvt  # noqa: E402
from gvt_torch import (FrameCnn, MaskedAttention, SelfBlock, _close,  # noqa: E402
                       count_params, extracted, last_step, positions)

# ----------------------------------------------------------------------------
# Configuration: MultConfig, EarlyFusionConfig; serde names and defaults. The task
# side both take as `inputs` is GvtConfig (gvt_torch.py: presets, normalise_config,
# validate, vitac_flops). Sizes are (w, h).
# ----------------------------------------------------------------------------
# MultConfig::{d1, d0, small}
MULT_D1 = dict(inputs=gvt.PRESETS["d1"], dim=30, heads=5, cross_layers=5, memory_layers=3,
               attention_mask=True, dropout=0.1)
MULT_PRESETS = {
    "d1": MULT_D1,
    "d0": dict(MULT_D1, inputs=gvt.PRESETS["d0"]),
    "small": dict(MULT_D1, inputs=gvt.PRESETS["small"], dim=16, heads=2, cross_layers=1,
                  memory_layers=1),
}
# EarlyFusionConfig::{d1, d0, small}
EF_D1 = dict(inputs=gvt.PRESETS["d1"], taxels_per_frame=4, dim=64, heads=4, layers=3,
             dropout=0.1)
EF_PRESETS = {
    "d1": EF_D1,
    "d0": dict(EF_D1, inputs=gvt.PRESETS["d0"]),
    "small": dict(EF_D1, inputs=gvt.PRESETS["small"], dim=16, heads=2, layers=1),
}
PRESETS = {"mult": MULT_PRESETS, "early-fusion": EF_PRESETS}
FIELDS = {m: list(p["d1"]) for m, p in PRESETS.items()}

# Parameter counts of the Rust model (Burn's num_params = the values `vitac export`
# writes), keyed (model, preset, tactile channels the preset was fitted to: the
# tactile input's last dimension, as fit_to_data reads it; images ignore it):
# d1 at `vitac bench`'s 8 synthetic channels (the project README), the rest from
# exports of 1-epoch runs of the current layout on slip-taxel (2 x 48 taxel
# channels, x 2 with taxel_change, x taxels_per_frame stacked) and slip-gelsight.
PROJECT_PARAMS = {
    ("mult", "d1", 8): 212_226,
    ("mult", "d1", 96): 214_866,
    ("mult", "small", 192): 24_914,
    ("mult", "d0", 8): 237_490,
    ("early-fusion", "d1", 4 * 96): 157_026,
    ("early-fusion", "small", 4 * 192): 21_682,
    ("early-fusion", "d0", 8): 160_130,
}


def normalise_config(model, c):
    """A config dict (a preset, or the JSON of `vitac.config`) with every field, sizes
    as tuples, enum names checked; unknown fields are an error (serde's for a typo)."""
    if model not in PRESETS:
        raise ValueError(f"model {model!r}: this script mirrors {sorted(PRESETS)}")
    c = copy.deepcopy(c)
    tag = c.pop("model", model)
    if tag != model:
        raise ValueError(f"config of model {tag!r}, not {model!r}")
    missing = [k for k in FIELDS[model] if k not in c]
    extra = [k for k in c if k not in FIELDS[model]]
    if missing or extra:
        raise ValueError(f"config: missing fields {missing}, unknown fields {extra}")
    c["inputs"] = gvt.normalise_config(c["inputs"], "inputs")
    return c


def apply_sets(model, c, sets):
    """`--set key=value` (value JSON, else a string; `inputs.x` reaches GvtConfig)."""
    c = copy.deepcopy(c)
    for s in sets:
        k, v = parse_set(s)
        path = k.split(".")
        node, fields = c, FIELDS[model]
        for p in path[:-1]:
            if p != "inputs" or not isinstance(node.get(p), dict):
                raise ValueError(f"--set {k}: no such nested field")
            node, fields = node[p], list(gvt.D1)
        if path[-1] not in fields:
            raise ValueError(f"--set {k}: not a field of the {model} config")
        node[path[-1]] = v
    return normalise_config(model, c)


def fit_to_data(model, c, channels):
    """ModelSpec::fit_to_data with the tactile input's last dimension `channels`
    (taxels only; images are sized by the config)."""
    c = copy.deepcopy(c)
    g = c["inputs"]
    if g["tactile_format"] == "taxels":
        g["tactile_width"] = (channels if model == "mult"
                              else channels // max(c["taxels_per_frame"], 1))
    return c


def step_features(c):
    """EarlyFusionConfig::step_features: the frame's CNN and the stacked tactile data."""
    g = c["inputs"]
    tactile = (c["taxels_per_frame"] * max(g["tactile_width"], 1)
               if g["tactile_format"] == "taxels" else 4 * g["cnn_channels"])
    return 4 * g["cnn_channels"] + tactile


def validate(model, c):
    """Port of MultConfig / EarlyFusionConfig ::validate: None, or the Rust message."""
    g = c["inputs"]
    if c["heads"] == 0 or c["dim"] % c["heads"]:
        return f"dim {c['dim']} does not split into {c['heads']} heads"
    if model == "mult":
        if g["modality"] != "both":
            return "MulT fuses two modalities: inputs.modality must be both"
        if c["cross_layers"] == 0:
            return "MulT needs at least one cross-modal layer"
        if g["taxel_hidden"] > 0:
            return "MulT maps taxels with its own projection: inputs.taxel_hidden must be 0"
    else:
        if g["modality"] != "both":
            return "early fusion fuses two modalities: inputs.modality must be both"
        if c["taxels_per_frame"] == 0 or c["layers"] == 0:
            return "taxels_per_frame and layers must be positive"
    return gvt.validate(g)


def vitac_flops(model, c):
    """Port of MultConfig::flops / EarlyFusionConfig::flops."""
    g = c["inputs"]
    cnn_share = gvt.vitac_flops(dict(g, specific_layers=0, cross_layers=0, fusion_layers=0))
    d = float(c["dim"])
    if model == "mult":
        lv, lt = float(g["vision_frames"]), float(g["tactile_steps"])

        def layer(l, m):
            return 2.0 * (4.0 * l * d * d + 2.0 * l * m * d + 8.0 * l * d * d)

        return (cnn_share + c["cross_layers"] * (layer(lv, lt) + layer(lt, lv))
                + c["memory_layers"] * (layer(lv, lv) + layer(lt, lt))
                + 2.0 * 3.0 * (2.0 * d) * (2.0 * d))
    l = float(g["vision_frames"])
    layer = 2.0 * (4.0 * l * d * d + 2.0 * l * l * d + 4.0 * l * d * d)
    return (cnn_share + 2.0 * l * step_features(c) * d + c["layers"] * layer
            + 2.0 * d * g["fc_hidden"])


# ----------------------------------------------------------------------------
# MulT (mult.rs)
# ----------------------------------------------------------------------------
class MultLayer(nn.Module):
    """mult.rs MultLayer: pre-LN; the same `norm` on the queries and on the source
    sequence (keys = values); a ReLU feed-forward of 4x width; dropout on both
    residual branches."""

    def __init__(self, d, heads, dropout):
        super().__init__()
        self.norm = nn.LayerNorm(d, eps=1e-5)
        self.attention = MaskedAttention(d, heads)
        self.norm_ff = nn.LayerNorm(d, eps=1e-5)
        self.fc1 = nn.Linear(d, 4 * d)
        self.fc2 = nn.Linear(4 * d, d)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x, kv=None, key_mask=None, lag=None):
        """x [B, Lq, d], kv [B, Lk, d] (None: x), key mask [B, Lk], lag [B] ->
        ([B, Lq, d], weights [B, h, Lq, Lk])."""
        q = self.norm(x)
        kv = q if kv is None else self.norm(kv)
        ctx, w = self.attention.forward_banded(q, kv, key_mask, lag)
        x = x + self.dropout(ctx)
        h = self.fc2(F.relu(self.fc1(self.norm_ff(x))))
        return x + self.dropout(h), w


class MultBranch(nn.Module):
    """One target modality: its CNN (images), the kernel-1 Conv1D without bias
    (`project`), the cross-modal layers from the other modality, its memory layers."""

    def __init__(self, c, vision):
        super().__init__()
        g, d = c["inputs"], c["dim"]
        images = vision or g["tactile_format"] == "images"
        self.cnn = FrameCnn(g["cnn_channels"]) if images else None
        self.project = nn.Linear(extracted(g, vision), d, bias=False)
        self.cross = nn.ModuleList([MultLayer(d, c["heads"], c["dropout"])
                                    for _ in range(c["cross_layers"])])
        self.memory = nn.ModuleList([MultLayer(d, c["heads"], c["dropout"])
                                     for _ in range(c["memory_layers"])])


class Mult(nn.Module):
    def __init__(self, c):
        super().__init__()
        c = normalise_config("mult", c)
        err = validate("mult", c)
        if err:
            raise ValueError(f"invalid mult configuration: {err}")
        self.c = c
        d = c["dim"]
        self.vision = MultBranch(c, True)
        self.tactile = MultBranch(c, False)
        self.proj1 = nn.Linear(2 * d, 2 * d)
        self.proj2 = nn.Linear(2 * d, 2 * d)
        self.out = nn.Linear(2 * d, 2)
        self.dropout = nn.Dropout(c["dropout"])

    def check(self, x):
        """Network::check: taxels must have the fitted width."""
        g = self.c["inputs"]
        t = x.get("tactile")
        if g["tactile_format"] == "taxels" and t is not None and t.shape[-1] != g["tactile_width"]:
            raise ValueError(f"tactile input: expected {g['tactile_width']} channels a step, "
                             f"as in training, found {list(t.shape)}")

    def embed(self, branch, x, name):
        """A modality's embedded steps [B, L, d]: project(features) * sqrt(d) + positions."""
        if x.get(name) is None:
            return None
        features = branch.cnn(x[name]) if branch.cnn is not None else x[name]
        h = branch.project(features)
        _, l, d = h.shape
        return h * math.sqrt(d) + positions(l, d, h.device)

    def forward(self, x, keep_attention=False):
        """x: {"vision": [B, Lv, 3, H, W], "tactile": [B, Lt, C] or [B, Lt, 3, H, W],
        "vision.mask", "tactile.mask": [B, L] (optional)} -> logits [B, 2] (and the two
        last cross-modal weight maps, tactile->vision first)."""
        v, t = self.embed(self.vision, x, "vision"), self.embed(self.tactile, x, "tactile")
        if v is None or t is None:
            b = next(iter(val for val in x.values() if val is not None)).shape[0]
            z = torch.zeros(b, 2, device=self.out.weight.device)
            return (z, []) if keep_attention else z
        v, t = self.dropout(v), self.dropout(t)
        mv, mt = x.get("vision.mask"), x.get("tactile.mask")
        b = v.shape[0]

        def lengths(m, full):
            if m is None:
                return torch.full((b,), full, dtype=torch.long, device=v.device)
            return m.sum(1).round().long()

        lags = (lengths(mv, v.shape[1]) - lengths(mt, t.shape[1])).abs()
        lag = lags if self.c["attention_mask"] else None
        memory_lag = torch.zeros_like(lags) if self.c["attention_mask"] else None
        attention, last = [], []
        for target, source, m_target, m_source, branch in [
                (v, t, mv, mt, self.vision), (t, v, mt, mv, self.tactile)]:
            h, weights = target, None
            for layer in branch.cross:
                h, weights = layer(h, source, m_source, lag)
            if weights is not None:
                attention.append(weights)
            for layer in branch.memory:
                h = layer(h, None, m_target, memory_lag)[0]
            last.append(last_step(h, m_target))
        joint = torch.cat(last, 1)
        hidden = self.proj2(self.dropout(F.relu(self.proj1(joint))))
        logits = self.out(hidden + joint)
        return (logits, attention) if keep_attention else logits


# ----------------------------------------------------------------------------
# Early fusion (early_fusion.rs)
# ----------------------------------------------------------------------------
class EarlyFusion(nn.Module):
    def __init__(self, c):
        super().__init__()
        c = normalise_config("early-fusion", c)
        err = validate("early-fusion", c)
        if err:
            raise ValueError(f"invalid early-fusion configuration: {err}")
        self.c = c
        g = c["inputs"]
        self.vision_cnn = FrameCnn(g["cnn_channels"])
        self.tactile_cnn = FrameCnn(g["cnn_channels"]) if g["tactile_format"] == "images" else None
        self.embed = nn.Linear(step_features(c), c["dim"])
        self.blocks = nn.ModuleList([SelfBlock(c["dim"], c["heads"], c["dropout"])
                                     for _ in range(c["layers"])])
        self.fc1 = nn.Linear(c["dim"], g["fc_hidden"])
        self.fc2 = nn.Linear(g["fc_hidden"], 2)
        self.dropout = nn.Dropout(c["dropout"])

    def check(self, x):
        """Network::check: the stacked taxel width must be the fitted one."""
        c = self.c
        if c["inputs"]["tactile_format"] == "taxels":
            want = c["taxels_per_frame"] * c["inputs"]["tactile_width"]
            if x["tactile"].shape[2] != want:
                raise ValueError(f"tactile input: expected {want} channels a step (as in "
                                 f"training), found {list(x['tactile'].shape)}")

    def forward(self, x, keep_attention=False):
        """x: {"vision": [B, L, 3, H, W], "tactile": [B, L, k C] or [B, L, 3, H, W] on
        the camera's steps, "vision.mask": [B, L] (optional)} -> logits [B, 2]."""
        vision = self.vision_cnn(x["vision"])
        tactile = self.tactile_cnn(x["tactile"]) if self.tactile_cnn is not None else x["tactile"]
        steps = torch.cat([vision, tactile], 2)
        mask = x.get("vision.mask")
        l = steps.shape[1]
        h = self.embed(steps) + positions(l, self.c["dim"], steps.device)
        for block in self.blocks:
            h = block(h, mask)
        last = last_step(h, mask)
        logits = self.fc2(self.dropout(F.relu(self.fc1(last))))
        return (logits, []) if keep_attention else logits


MODELS = {"mult": Mult, "early-fusion": EarlyFusion}


# ----------------------------------------------------------------------------
# Export, probe, inputs
# ----------------------------------------------------------------------------
def model_from_export(path):
    """A `vitac export` file -> (model name, config, model with its weights, strict)."""
    tensors, meta = read_safetensors(path)
    name = meta.get("vitac.model")
    if name not in MODELS:
        raise ValueError(f"{path}: model {name!r}, this script mirrors {sorted(MODELS)}")
    if "vitac.config" not in meta:
        raise ValueError(f"{path}: no vitac.config metadata (not a `vitac export` file?)")
    c = normalise_config(name, json.loads(meta["vitac.config"]))
    model = MODELS[name](c)
    # The export's names are the torch module paths (module attributes = Rust fields).
    model.load_state_dict(tensors, strict=True)
    return name, c, model


def input_shapes(model, c):
    """The task's inputs as bench.rs / the export's probe build them: name ->
    (shape after the batch, variable length); 8 taxel channels where the data
    would decide (synthetic_facts)."""
    g = c["inputs"]
    (vw, vh), (tw, th) = g["vision_size"], g["tactile_size"]
    lv = g["vision_frames"]
    lt = g["tactile_steps"] if model == "mult" else lv  # early fusion: the camera's clock
    tactile = [lt, 8] if g["tactile_format"] == "taxels" else [lt, 3, th, tw]
    return {"vision": ([lv, 3, vh, vw], True), "tactile": (tactile, True)}


def random_inputs(model, c, b, gen=None, channels=None):
    """bench.rs random_batch: every input U(0, 1), masks of ones on variable-length
    inputs; taxels with the model's fitted width (or `channels`)."""
    out = {}
    g = c["inputs"]
    for name, (shape, var) in input_shapes(model, c).items():
        shape = list(shape)
        if name == "tactile" and g["tactile_format"] == "taxels":
            shape[-1] = channels or (g["tactile_width"] if model == "mult"
                                     else c["taxels_per_frame"] * g["tactile_width"])
        out[name] = torch.rand(b, *shape, generator=gen)
        if var:
            out[f"{name}.mask"] = torch.ones(b, shape[0])
    return out


def read_probe(path):
    tensors, _ = read_safetensors(path)
    heads = {k[len("logits."):]: v for k, v in tensors.items() if k.startswith("logits.")}
    if list(heads) != ["slip"]:
        raise ValueError(f"{path}: heads {list(heads)}, expected slip")
    inputs = {k: v for k, v in tensors.items() if not k.startswith("logits.")}
    unknown = [k for k in inputs if k not in ("vision", "tactile", "vision.mask", "tactile.mask")]
    if unknown:
        raise ValueError(f"{path}: inputs {unknown} are not this model's")
    return inputs, heads["slip"]


def pad_inputs(model, x, lengths, gen=None):
    """End-pads each input of `x` to lengths[name] steps with garbage (U(20, 40) for
    series, U(0, 1) frames) and writes masks: 1 at the real steps, 0 after."""
    out = {}
    for name in ("vision", "tactile"):
        v = x[name]
        b, l = v.shape[:2]
        target = lengths[name]
        m = x.get(f"{name}.mask", torch.ones(b, l))
        if target > l:
            extra = torch.rand(b, target - l, *v.shape[2:], generator=gen)
            if v.dim() == 3:
                extra = 20.0 + 20.0 * extra
            v = torch.cat([v, extra], 1)
            m = torch.cat([m, torch.zeros(b, target - l)], 1)
        out[name], out[f"{name}.mask"] = v, m
    return out


def run_probe(model, path, gen=None):
    """The probe's inputs through `model` (eval, no grad) -> (max |logit diff|, max
    |probe logit|, shape, max |logit diff| with the inputs end-padded and masked)."""
    x, ref = read_probe(path)
    model.eval()
    model.check(x)
    with torch.no_grad():
        logits = model(x)
        assert tuple(logits.shape) == tuple(ref.shape), (logits.shape, ref.shape)
        lv, lt = x["vision"].shape[1], x["tactile"].shape[1]
        # Padding at the end, masked: the Rust model ignores it (its unit tests);
        # MulT pads the two streams by different amounts, early fusion by the same.
        pads = {"vision": lv + 3, "tactile": lt + (5 if isinstance(model, Mult) else 3)}
        padded = model(pad_inputs(model, x, pads, gen))
    return ((logits - ref).abs().max().item(), ref.abs().max().item(), tuple(ref.shape),
            (padded - ref).abs().max().item())


def run_short_probe(model, path_full, path_short, gen=None):
    """Sample 0 of the full-length probe and sample 1 of the short one (same weights,
    shorter windows), the latter end-padded to the former's lengths with masks, in one
    batch -> max |logit diff| against the two probes' Rust logits, and the lengths."""
    xf, rf = read_probe(path_full)
    xs, rs = read_probe(path_short)
    lengths = {n: xf[n].shape[1] for n in ("vision", "tactile")}
    for n in lengths:
        if xs[n].shape[1] > lengths[n]:
            raise ValueError(f"{path_short}: {n} is longer than in {path_full}")
    xs = pad_inputs(model, xs, lengths, gen)
    xf = pad_inputs(model, xf, lengths, gen)
    batch = {k: torch.cat([xf[k][:1], xs[k][1:2]], 0) for k in xf}
    ref = torch.cat([rf[:1], rs[1:2]], 0)
    model.eval()
    with torch.no_grad():
        logits = model(batch)
    real = {n: batch[f"{n}.mask"].sum(1).tolist() for n in lengths}
    return (logits - ref).abs().max().item(), ref.abs().max().item(), real


# ----------------------------------------------------------------------------
# Reporting
# ----------------------------------------------------------------------------
def params_by_part(m):
    parts = {}
    for name, p in m.named_parameters():
        bits = name.split(".")
        key = bits[0] if bits[0] not in ("vision", "tactile") else f"{bits[0]}.{bits[1]}"
        parts[key] = parts.get(key, 0) + p.numel()
    return parts


def describe(name, c, model):
    g = c["inputs"]
    tact = (f"taxels, {g['tactile_width']} channels a step"
            + (f" (x {c['taxels_per_frame']} stacked a frame)" if name == "early-fusion" else "")
            if g["tactile_format"] == "taxels"
            else f"GelSight images {g['tactile_size'][0]}x{g['tactile_size'][1]}")
    lt = g["tactile_steps"] if name == "mult" else g["vision_frames"]
    print(f"{name} (vitac layout): camera {g['vision_frames']} frames "
          f"{g['vision_size'][0]}x{g['vision_size'][1]}, tactile {lt} steps of {tact}; "
          f"CNN {g['cnn_channels']}/{2 * g['cnn_channels']}/{4 * g['cnn_channels']}")
    if name == "mult":
        print(f"  dim {c['dim']}, heads {c['heads']}, cross-modal layers {c['cross_layers']} "
              f"a direction, memory layers {c['memory_layers']}, attention_mask "
              f"{c['attention_mask']} (band lag |Lv - Lt| = "
              f"{abs(g['vision_frames'] - g['tactile_steps'])} at full windows), "
              f"dropout {c['dropout']}; project {extracted(g, True)} / "
              f"{extracted(g, False)} -> {c['dim']}, head {2 * c['dim']} -> 2")
    else:
        print(f"  step features {step_features(c)} -> dim {c['dim']}, heads {c['heads']}, "
              f"layers {c['layers']}, dropout {c['dropout']}, head {c['dim']} -> "
              f"{g['fc_hidden']} -> 2")


def bench(name, c, args):
    # bench.rs's protocol (mirror_harness.bench_protocol), eager only.
    y = torch.tensor([i % 2 for i in range(8)])
    return bench_protocol(args, lambda: MODELS[name](c), lambda b: random_inputs(name, c, b),
                          lambda f, x: f(x).numpy(),  # host read, as bench.rs's host_logits
                          lambda m, x: F.cross_entropy(m(x), y), compile=False)


# ----------------------------------------------------------------------------
# Self-test: ports of the Rust unit tests (attention.rs, mult.rs, early_fusion.rs)
# and checks of the mirror's own parts.
# ----------------------------------------------------------------------------
def _mask(real, total):
    return torch.tensor([[1.0 if i < real else 0.0 for i in range(total)]])


def selftest():
    torch.manual_seed(0)
    with torch.no_grad():
        # attention.rs padding_changes_nothing_and_gets_zero_weight
        attn = MaskedAttention(8, 2)
        real = torch.randn(1, 5, 8)
        padded = torch.cat([real, 50.0 + 40.0 * torch.rand(1, 3, 8)], 1)
        plain, _ = attn.forward_banded(real, real)
        masked, w = attn.forward_masked(padded, padded, _mask(5, 8), False)
        assert _close(plain, masked[:, :5]) < 1e-5
        assert (w[..., 5:] == 0).all() and (w.sum(3) - 1).abs().max() < 1e-5
        # attention.rs causal_queries_see_no_later_keys
        attn = MaskedAttention(4, 1)
        x = torch.randn(2, 4, 4)
        _, w = attn.forward_masked(x, x, None, True)
        for i in range(4):
            assert (w[:, :, i, i + 1:] == 0).all() and (w[:, :, i, :i + 1] > 0).all()
        assert abs(w[0, 0, 0, 0].item() - 1.0) < 1e-6
        # mult.rs the_band_mask_is_mults: Lq 3, Lk 5, lag 2: query i sees j <= i + 2.
        layer = MultLayer(4, 1, 0.0)
        _, w = layer(torch.randn(1, 3, 4), torch.randn(1, 5, 4), None, torch.tensor([2]))
        for i in range(3):
            for j in range(5):
                assert (w[0, 0, i, j] > 0).item() == (j <= i + 2), (i, j)
        # sequence.rs last_step: the last real step of each sample, all of one step.
        x = torch.randn(3, 4, 2)
        m = torch.tensor([[1.0, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]])
        ls = last_step(x, m)
        assert _close(ls, torch.stack([x[0, 3], x[1, 1], x[2, 0]])) == 0
        assert _close(last_step(x), x[:, 3]) == 0
        # sequence.rs positions: sin / cos pairs at the Vaswani rates.
        pe = positions(7, 6)[0]
        assert abs(pe[3, 2].item() - math.sin(3 / 10000 ** (2 / 6))) < 1e-6
        assert abs(pe[5, 5].item() - math.cos(5 / 10000 ** (4 / 6))) < 1e-6

        # mult.rs presets_give_two_logits_and_padding_changes_nothing
        for name in ("d1", "d0"):
            c = fit_to_data("mult", normalise_config("mult", MULT_PRESETS[name]), 96)
            assert validate("mult", c) is None
            m = Mult(c).eval()
            x = random_inputs("mult", c, 1)
            logits, att = m(x, keep_attention=True)
            assert tuple(logits.shape) == (1, 2) and len(att) == 2
        c = fit_to_data("mult", normalise_config("mult", MULT_PRESETS["small"]), 12)
        m = Mult(c).eval()
        real_v, real_t = torch.rand(1, 3, 3, 24, 32), torch.randn(1, 7, 12)
        short = {"vision": real_v, "tactile": real_t}
        padded = {"vision": torch.cat([real_v, torch.rand(1, 2, 3, 24, 32)], 1),
                  "vision.mask": _mask(3, 5),
                  "tactile": torch.cat([real_t, 20 + 20 * torch.rand(1, 4, 12)], 1),
                  "tactile.mask": _mask(7, 11)}
        for banded in (True, False):
            m.c["attention_mask"] = banded
            assert _close(m(short), m(padded)) < 1e-4, banded
        m.c["attention_mask"] = True
        # Unequal real lengths in one batch: each sample as it would be alone.
        batch = {"vision": torch.cat([padded["vision"], torch.rand(1, 5, 3, 24, 32)], 0),
                 "vision.mask": torch.cat([_mask(3, 5), _mask(5, 5)], 0),
                 "tactile": torch.cat([padded["tactile"], torch.randn(1, 11, 12)], 0),
                 "tactile.mask": torch.cat([_mask(7, 11), _mask(11, 11)], 0)}
        alone = m({k: v[1:] for k, v in batch.items() if not k.endswith("mask")})
        both = m(batch)
        assert _close(both[:1], m(short)) < 1e-4 and _close(both[1:], alone) < 1e-4
        # The band does something: without it the padded-in-batch logits differ.
        m.c["attention_mask"] = False
        assert _close(m(short), both[:1]) > 1e-6
        m.c["attention_mask"] = True
        # A missing stream: zeros, as the Rust forward.
        assert _close(m({"vision": real_v}), torch.zeros(1, 2)) == 0

        # early_fusion.rs padding_is_ignored_and_taxels_count (small, 6 taxel channels)
        c = normalise_config("early-fusion", dict(EF_PRESETS["small"], dropout=0.0))
        c = fit_to_data("early-fusion", c, 4 * 6)
        assert c["inputs"]["tactile_width"] == 6 and validate("early-fusion", c) is None
        m = EarlyFusion(c).eval()
        w_, h_ = c["inputs"]["vision_size"]
        vision, taxels = torch.rand(1, 3, 3, h_, w_), torch.randn(1, 3, 24)
        ref = m({"vision": vision, "tactile": taxels})
        pad = m({"vision": torch.cat([vision, torch.ones(1, 2, 3, h_, w_)], 1),
                 "tactile": torch.cat([taxels, torch.full((1, 2, 24), 9.0)], 1),
                 "vision.mask": _mask(3, 5), "tactile.mask": _mask(3, 5)})
        assert _close(ref, pad) < 1e-5
        assert _close(ref, m({"vision": vision, "tactile": taxels + 1.0})) > 1e-6
        m.check({"vision": vision, "tactile": taxels})
        try:
            m.check({"vision": vision, "tactile": torch.randn(1, 3, 8)})
            raise AssertionError("a taxel width other than the fitted one was accepted")
        except ValueError:
            pass
        # early_fusion.rs the_tactile_input_follows_the_camera_clock (the fitted width;
        # the task side is not mirrored): 96 channels, 4 a frame.
        c = fit_to_data("early-fusion", normalise_config("early-fusion", EF_PRESETS["small"]),
                        4 * 96)
        assert c["inputs"]["tactile_width"] == 96 and step_features(c) == 32 + 4 * 96
        d0 = normalise_config("early-fusion", EF_PRESETS["d0"])
        assert validate("early-fusion", d0) is None and step_features(d0) == 128
        assert tuple(EarlyFusion(d0).eval()(random_inputs("early-fusion", d0, 2)).shape) == (2, 2)

    # validate refusals (mult.rs / early_fusion.rs / gvt.rs messages)
    mult_d1 = normalise_config("mult", MULT_D1)
    ef_d1 = normalise_config("early-fusion", EF_D1)
    cases = [("mult", dict(mult_d1, heads=4), "does not split into 4 heads"),
             ("mult", dict(mult_d1, cross_layers=0), "at least one cross-modal layer"),
             ("mult", dict(mult_d1, inputs=dict(mult_d1["inputs"], modality="vision")),
              "must be both"),
             ("mult", dict(mult_d1, inputs=dict(mult_d1["inputs"], taxel_hidden=8)),
              "taxel_hidden must be 0"),
             ("mult", dict(mult_d1, inputs=dict(mult_d1["inputs"], heads=3)),
              "does not split into heads = 3"),
             ("early-fusion", dict(ef_d1, taxels_per_frame=0), "must be positive"),
             ("early-fusion", dict(ef_d1, layers=0), "must be positive"),
             ("early-fusion", dict(ef_d1, inputs=dict(ef_d1["inputs"], modality="tactile")),
              "must be both")]
    for name, cfg, msg in cases:
        e = validate(name, cfg)
        assert e and msg in e, (name, e, msg)
        try:
            MODELS[name](cfg)
            raise AssertionError(f"{name}: {msg!r} was accepted")
        except ValueError:
            pass
    for name, presets in PRESETS.items():
        for p in presets:
            assert validate(name, normalise_config(name, presets[p])) is None, (name, p)
    # The presets' parameter counts are the Rust model's (`vitac export` of runs).
    for (name, preset, ch), n in PROJECT_PARAMS.items():
        c = fit_to_data(name, normalise_config(name, PRESETS[name][preset]), ch)
        got = count_params(MODELS[name](c))
        assert got == n, f"{name} {preset} at {ch} channels: {got:,} parameters, vitac {n:,}"

    # Every switch builds and runs, in train mode too (dropout), every parameter
    # gets a gradient.
    variants = [("mult", "small", {}), ("mult", "small", {"attention_mask": False}),
                ("mult", "d0", {"inputs.vision_frames": 5, "memory_layers": 0}),
                ("mult", "small", {"inputs.tactile_format": "images", "cross_layers": 2}),
                ("early-fusion", "small", {}), ("early-fusion", "d0", {"layers": 2}),
                ("early-fusion", "small", {"taxels_per_frame": 2, "inputs.fc_hidden": 8})]
    for name, preset, sets in variants:
        c = apply_sets(name, PRESETS[name][preset], [f"{k}={json.dumps(v)}"
                                                     for k, v in sets.items()])
        c = fit_to_data(name, c, 8)
        m = MODELS[name](c).train()
        x = random_inputs(name, c, 4)
        loss = F.cross_entropy(m(x), torch.tensor([0, 1, 0, 1]))
        loss.backward()
        unused = [k for k, p in m.named_parameters() if p.grad is None]
        assert not unused, (name, preset, sets, unused)

    # safetensors round trip, strict names.
    import tempfile
    c = fit_to_data("mult", normalise_config("mult", dict(MULT_PRESETS["small"],
                                                          memory_layers=2)), 12)
    m = Mult(c).eval()
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "m.safetensors")
        cfg = json.loads(json.dumps({"model": "mult", **c}))
        write_safetensors(path, m.state_dict(),
                          {"vitac.model": "mult", "vitac.config": json.dumps(cfg)})
        name, c2, m2 = model_from_export(path)
        assert name == "mult" and c2 == c
        x = random_inputs("mult", c, 2)
        with torch.no_grad():
            assert _close(m(x), m2.eval()(x)) == 0.0
        names = set(m.state_dict())
        assert "vision.cnn.convs.2.bias" in names and not any(
            n.startswith("tactile.cnn") for n in names)
        assert "tactile.project.weight" in names and "tactile.project.bias" not in names
        assert any(n.startswith("vision.memory.1.") for n in names)
    print("selftest ok: ports of the attention / mult / early_fusion unit tests, "
          "last_step, positions, validation messages, every switch in train mode, "
          "safetensors round trip")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", choices=sorted(MODELS), default=None)
    add_args(ap, ["d1", "d0", "small"], "d1",
             set_help="a config field (value JSON or a string; inputs.x reaches the "
             "GvtConfig fields), as `vitac train --set`", tol_help=None, compile=False,
             after={"--set": lambda ap: ap.add_argument(
                        "--taxel-channels", type=int, default=8,
                        help="taxel channels a preset is fitted to (vitac bench: 8)"),
                    "--probe": lambda ap: ap.add_argument(
                        "--short-probe", help="a probe of the same weights with shorter "
                        "windows: mixed, padded and masked, against both probes' logits")})
    args = ap.parse_args()
    set_threads(args)
    if args.selftest:
        selftest()
        return
    if (args.probe or args.short_probe) and not args.weights:
        ap.error("--probe needs --weights (the export the probe was written with)")
    if args.short_probe and not args.probe:
        ap.error("--short-probe needs --probe (the full-length probe of the same weights)")
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    if args.weights:
        if args.set:
            ap.error("--set does not apply to --weights (the file holds the config)")
        name, c, model = model_from_export(args.weights)
        if args.model and args.model != name:
            ap.error(f"--model {args.model}, but {args.weights} holds {name}")
        label = os.path.basename(args.weights)
        file_values = sum(t.numel() for t in read_safetensors(args.weights)[0].values())
    else:
        name = args.model or "mult"
        c = fit_to_data(name, apply_sets(name, PRESETS[name][args.preset], args.set),
                        args.taxel_channels)
        model = MODELS[name](c)
        label = args.preset
        file_values = None
    params = count_params(model)
    out = {"model": name, "preset": label, "params": params}
    log = quiet_log(args)
    if not args.json_only:
        describe(name, c, model)
    log("parameters by part: " + ", ".join(f"{k} {v:,}" for k, v in params_by_part(model).items()))
    proj = (PROJECT_PARAMS.get((name, args.preset, args.taxel_channels))
            if not args.set and not args.weights else None)
    rc = log_params(log, params, proj, label, file_values)

    if args.probe:
        diff, mag, shape, pdiff = run_probe(model, args.probe, gen)
        log(f"probe {os.path.basename(args.probe)}: logits.slip {shape}, max |logit "
            f"difference| {diff:.3e}, largest |logit| {mag:.4f}; end-padded and masked "
            f"{pdiff:.3e}" + ("" if max(diff, pdiff) <= args.tol else
                               f"  ABOVE --tol {args.tol:g}"))
        out.update(probe_max_abs_diff=diff, probe_max_abs_logit=mag, padded_max_abs_diff=pdiff)
        if max(diff, pdiff) > args.tol:
            rc = 1
    if args.short_probe:
        sdiff, smag, real = run_short_probe(model, args.probe, args.short_probe, gen)
        log(f"short probe {os.path.basename(args.short_probe)}: one batch of real lengths "
            + ", ".join(f"{k} {[int(v) for v in r]}" for k, r in real.items())
            + f", max |logit difference| {sdiff:.3e}, largest |logit| {smag:.4f}"
            + ("" if sdiff <= args.tol else f"  ABOVE --tol {args.tol:g}"))
        out.update(short_max_abs_diff=sdiff, short_max_abs_logit=smag)
        if sdiff > args.tol:
            rc = 1

    with torch.no_grad():
        logits = model.eval()(random_inputs(name, c, 2))
    assert tuple(logits.shape) == (2, 2), logits.shape
    log(f"forward ok: logits {tuple(logits.shape)}")
    report_flops(args, log, out, vitac_flops(name, c),
                 lambda: count_flops(model, random_inputs(name, c, 1)), digits=5)
    if args.bench:
        check_busy(out)
        r = bench(name, c, args)
        out.update(r)
        log_bench(log, r, compiled=False, eager=False)
    finish(out, rc, first=["model"] + FIRST)


if __name__ == "__main__":
    main()
