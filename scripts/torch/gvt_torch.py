#!/usr/bin/env python3
"""GVT-Transformer exactly as vitac builds it, in PyTorch: a mirror to check and time against.

Mirrors, module for module, crates/vitac-models/src/models/gvt.rs and the blocks it
uses in crates/vitac-models/src/nn/ (attention.rs forward_masked, mlp.rs, softmax.rs,
sequence.rs FrameCnn / positions / last_step, gelu.rs) at Burn 0.22.1, and `vitac
bench` (crates/vitac/src/bench.rs): the same parameter shapes and names (so the same
count, and `vitac export` files load with load_state_dict(strict=True)), the same
operator sequence, the same inputs and masks, the same timing protocol.
Shared helpers (safetensors, timing percentiles, the attention / MLP blocks' names)
come from strcmfnet_torch.py beside this file; slip_baselines_torch.py (MulT, early
fusion) takes GvtConfig's port and the shared blocks (FrameCnn, positions, last_step,
SelfBlock, the masked / banded attention) from this one.

Usage (a venv outside the repo with `pip install torch numpy`; nothing else):
  python gvt_torch.py --preset small                      # layout, params, FLOPs
  python gvt_torch.py --preset d1 --set modality=tactile --set cross_modal=false
  python gvt_torch.py --weights RUN.safetensors --probe PROBE.safetensors
  python gvt_torch.py --preset d0 --bench --threads 2
  python gvt_torch.py --selftest                          # ports of the Rust unit tests
Options: --set KEY=VALUE (a GvtConfig field, value JSON or a string, as `vitac train
  --set`; repeatable), --weights FILE (a `vitac export RUN --safetensors FILE`: the
  model is built from the file's `vitac.config` metadata, not from --preset),
  --probe FILE (the `--probe` file of the same export: its inputs and `<name>.mask`
  tensors are run through the loaded model in eval mode and the logits compared with
  `logits.slip`; exit status 1 if the largest difference exceeds --tol, default
  1e-4), --runs N (batch-1 runs, default 100), --warmup N (default 10; vitac: 3),
  --train-steps N (timed steps after one discarded, default 20), --compile
  (torch.compile the inference model; eager runs are timed alternately and reported
  as b1_eager_*), --no-flops, --json-only.
The last line printed is one JSON object:
  {"preset", "params", "gflops", "b1_p50_ms", "b1_p99_ms", "train_b8_ms", ...}
  (with --probe also "probe_max_abs_diff" and "probe_max_abs_logit").
  gflops = FLOPs counted by torch.utils.flop_counter on one batch-1 forward
  (matmuls and convolutions, 2 per multiply-add); gflops_vitac_formula = the port of
  GvtConfig::flops(), which `vitac bench` prints. The two agree on the full model to
  a few per cent (the formula leaves out the Conv1Ds, the taxel MLP, the residual
  projections and FC(hidden, 2), and sizes every cross-modal projection at the value
  width); on the ablations the formula is far above the count, since it adds the
  modal-specific layers of both modalities and the fusion layers at width dv + dt
  whatever `modality` and the ablation switches build.

Attention: every attention of GVT (modal-specific, cross-modal, fusion) is the
explicit masked path in Rust (`MultiHeadAttention::forward_masked`,
`CrossLayer::attend`): softmax(Q K^T / sqrt(d_head) + (mask - 1) * 1e9) V. The
mirror computes exactly that; there is no fused path to choose.

Inputs, as the Rust forward receives them (`Inputs`; what a probe holds): `vision`
[B, Lv, 3, H, W] in [0, 1] ((w, h) = vision_size), `tactile` [B, Lt, C] (taxels,
already standardised by the engine, C = tactile_width) or [B, Lt, 3, H, W]
(tactile_format = images), each with an optional [B, L] mask (1 real, 0 padding at
the end). A missing input leaves its branch out, as in the Rust forward.

Masks, as gvt.rs: padded steps are zeroed before the Conv1D (TemporalConv::forward),
the Conv1D output's mask is the input mask extended by the padding and narrowed
(output i real iff its last input is before the end plus the right padding), that
mask masks the keys of the modal-specific and fusion self-attention, the OTHER
modality's mask masks the keys of the cross-modal layers, and each sample's last
real step (sequence.rs last_step) is read out. Queries at padded steps are computed
and never read.

Timing protocol (bench.rs): batch 1, eval (dropout off), no autograd, logits read
back to the host each run, p50 / p99 = sorted[round((n - 1) q)]; training: fresh
model in train mode (dropout in every block and the head), batch 8, labels
[0,1,0,1,0,1,0,1] (bench.rs: i % classes), unweighted cross-entropy, backward,
AdamW(lr 1e-4, betas 0.9 / 0.999, eps 1e-5, weight decay 0.01), first step
discarded, median = sorted[n / 2]. Inputs: every input U(0, 1) (bench.rs
random_batch) at the task's full lengths with all-ones masks; taxels 8 channels
(bench.rs synthetic_facts fits tactile_width = 8).

Not bit-identical with the Rust model (none of it changes shapes, counts or FLOPs):
  * Random initial values differ (other RNG); the distributions are the same
    (gvt.rs `linear`: Xavier-uniform weights and biases, bound sqrt(6 / (in + out));
    mlp.rs Linears, Conv1d, Conv2d: Burn's default, Kaiming-uniform bound
    1 / sqrt(fan_in) for weights and biases, which is torch's default too;
    LayerNorm 1 / 0).
  * GELU: Rust's nn/gelu.rs evaluates erf by Abramowitz & Stegun 7.1.26 (|error|
    < 3e-7 |x|); torch's exact erf GELU here.
  * Float rounding: the same operations in another order inside the kernels.
  * The frozen-CNN feature cache (FrameCache) is not mirrored: it changes nothing
    the model computes (the Rust test holds cached = plain to 1e-5), only how often.
"""
import argparse
import json
import math
import os
import sys

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from mirror_harness import count_flops as harness_count_flops  # noqa: E402
from mirror_harness import (  # noqa: E402,F401
    add_args, bench_protocol, check_busy, check_weights_args, _close, finish, load_export,
    log_bench, log_params, probe_line, quiet_log, report_flops, set_fields,
    set_threads)
from strcmfnet_torch import (  # noqa: E402
    Mlp, MultiHeadAttention, read_safetensors, write_safetensors)

# ----------------------------------------------------------------------------
# Configuration: GvtConfig, its serde names and defaults. Sizes are (w, h).
# ----------------------------------------------------------------------------
# GvtConfig::d1(): Table 3 (D1), taxels.
D1 = dict(
    tactile_format="taxels",
    vision_frames=5, tactile_steps=11,
    vision_size=(64, 48), tactile_size=(64, 48),
    window_s=0.4, stride_s=0.05, reach_back=True,
    cnn_channels=16, taxel_hidden=0, taxel_change=False,
    conv_channels=(64, 32), conv_kernel=1, conv_padding=0,
    specific_layers=5, cross_layers=5, fusion_layers=5,
    heads=8, fusion_heads=8, fc_hidden=64, dropout=0.1,
    modality="both", modal_specific=True, cross_modal=True,
    slip_weight=10.0, lr=1e-6, batch_size=512,
    tactile_width=0, cache_frozen_features=True,
)
PRESETS = {
    "d1": D1,
    # GvtConfig::d0(): Table 1 (D0), camera + GelSight images.
    "d0": dict(D1, tactile_format="images", vision_frames=8, tactile_steps=8,
               vision_size=(80, 60), tactile_size=(80, 60), window_s=0.8, stride_s=0.1,
               conv_channels=(64, 64), conv_kernel=2, specific_layers=3, cross_layers=3,
               fusion_layers=5, heads=4, fusion_heads=4, lr=5e-5, batch_size=64,
               slip_weight=3.0),
    # GvtConfig::small(): test and quick-start size on taxels.
    "small": dict(D1, vision_size=(32, 24), cnn_channels=8, conv_channels=(32, 16),
                  specific_layers=1, cross_layers=1, fusion_layers=1, heads=2,
                  fusion_heads=2, fc_hidden=32, lr=1e-3, batch_size=32, taxel_change=True),
}
# serde(default) of the fields that have one (a config JSON may lack them).
SERDE_DEFAULTS = dict(reach_back=False, taxel_change=False, tactile_width=0,
                      cache_frozen_features=True)
TUPLE_FIELDS = ("vision_size", "tactile_size", "conv_channels")
# bench.rs synthetic_facts: a Series input's channel dimension is Dim::Any -> 8.
BENCH_TAXEL_WIDTH = 8
# Parameter counts of the Rust model (`vitac export` of 1-epoch runs of the current
# layout; taxel presets at 8 tactile channels, the bench's width).
PROJECT_PARAMS = {"d1": 1_211_138, "d0": 1_824_770, "small": 71_426}


def normalise_config(c, field=None):
    """A config dict (a preset, or the JSON of `vitac.config`) with every field, sizes as
    tuples, enum names checked; unknown fields are an error (as serde's would be).
    field: the name of the field that holds this GvtConfig inside another model's config
    (MulT / early fusion: "inputs"), for the messages; the ModelConfig tag `model` is
    only dropped at the top level (field None)."""
    c = dict(c)
    if field is None:
        c.pop("model", None)  # the ModelConfig tag
    for k, v in SERDE_DEFAULTS.items():
        c.setdefault(k, v)
    missing = [k for k in D1 if k not in c]
    extra = [k for k in c if k not in D1]
    if missing or extra:
        raise ValueError(f"config{' ' + field if field else ''}: missing fields {missing}, "
                         f"unknown fields {extra}")
    for k in TUPLE_FIELDS:
        c[k] = tuple(int(x) for x in c[k])
    enums = {"tactile_format": ("taxels", "images"), "modality": ("both", "vision", "tactile")}
    for k, allowed in enums.items():
        if c[k] not in allowed:
            raise ValueError(f"config: {field + '.' if field else ''}{k} = {c[k]!r}, "
                             f"expected one of {allowed}")
    return c


def apply_sets(c, sets):
    """`--set key=value` (value JSON, else a string), applied in order."""
    return normalise_config(set_fields(c, sets, D1, "GvtConfig"))


def fit_bench(c):
    """bench.rs: cfg.fit_to_data(&synthetic_facts) -> tactile_width 8 for taxels."""
    c = dict(c)
    if c["tactile_format"] == "taxels":
        c["tactile_width"] = BENCH_TAXEL_WIDTH
    return c


def has_vision(c):
    return c["modality"] != "tactile"


def has_tactile(c):
    return c["modality"] != "vision"


def fused(c, vision):
    """Width of a modality's fusion transformer: [specific || cross-modal]."""
    dv, dt = c["conv_channels"]
    own, other = (dv, dt) if vision else (dt, dv)
    if c["modality"] == "both" and c["cross_modal"]:
        return int(c["modal_specific"]) * own + other
    return own


def fused_width(c):
    return has_vision(c) * fused(c, True) + has_tactile(c) * fused(c, False)


def conv_len(c, n):
    """Steps out of the Conv1D for `n` steps in (saturating at 0)."""
    return max(n + 2 * c["conv_padding"] + 1 - c["conv_kernel"], 0)


def extracted(c, vision):
    """Features per step out of a modality's extractor."""
    if vision or c["tactile_format"] == "images":
        return 4 * c["cnn_channels"]
    if c["taxel_hidden"] > 0:
        return c["taxel_hidden"]
    return max(c["tactile_width"], 1)


def validate(c):
    """Port of GvtConfig::validate: None, or the Rust message."""
    dv, dt = c["conv_channels"]
    widths = []
    for vision, name, own in [(True, "visual", dv), (False, "tactile", dt)]:
        if (vision and has_vision(c)) or (not vision and has_tactile(c)):
            widths.append((name, own, c["heads"], "heads"))
            widths.append((name, fused(c, vision), c["fusion_heads"], "fusion_heads"))
    for what, width, heads, field in widths:
        if heads == 0 or width % heads:
            return f"the {what} width {width} does not split into {field} = {heads}"
    for what in ("vision_frames", "tactile_steps"):
        n = c[what]
        if conv_len(c, n) == 0:
            return (f"{what} = {n} is shorter than the Conv1D kernel {c['conv_kernel']} "
                    f"(padding {c['conv_padding']})")
    if not c["modal_specific"] and not c["cross_modal"]:
        return "modal_specific and cross_modal cannot both be off"
    if not c["modal_specific"] and c["modality"] != "both":
        return ("modal_specific = false needs both modalities (one has no cross-modal "
                "transformer)")
    if c["conv_kernel"] == 0 or c["cnn_channels"] == 0 or c["fc_hidden"] == 0:
        return "conv_kernel, cnn_channels and fc_hidden must be positive"
    if not (math.isfinite(c["slip_weight"]) and c["slip_weight"] > 0):
        return f"slip_weight {c['slip_weight']} must be positive"
    return None


def vitac_flops(c):
    """Port of GvtConfig::flops() (batch 1)."""
    dv, dt = float(c["conv_channels"][0]), float(c["conv_channels"][1])
    ch = float(c["cnn_channels"])

    def cnn(size):
        px = float(size[0] * size[1])
        return 2.0 * 9.0 * (px / 4.0 * 3.0 * ch + px / 16.0 * ch * 2.0 * ch
                            + px / 64.0 * 2.0 * ch * 4.0 * ch)

    lv = float(conv_len(c, c["vision_frames"]))
    lt = float(conv_len(c, c["tactile_steps"]))

    def layer(d, l, m):
        return 2.0 * (4.0 * l * d * d + 2.0 * l * m * d + 4.0 * l * d * d)

    f = 0.0
    if has_vision(c):
        f += c["vision_frames"] * cnn(c["vision_size"])
    if has_tactile(c) and c["tactile_format"] == "images":
        f += c["tactile_steps"] * cnn(c["tactile_size"])
    sl, cl, fl = (float(c[k]) for k in ("specific_layers", "cross_layers", "fusion_layers"))
    if c["modal_specific"]:
        f += sl * (layer(dv, lv, lv) + layer(dt, lt, lt))
    if c["cross_modal"] and c["modality"] == "both":
        f += cl * (layer(dt, lv, lt) + layer(dv, lt, lv))
    return (f + fl * (layer(dv + dt, lv, lv) + layer(dv + dt, lt, lt))
            + 2.0 * fused_width(c) * c["fc_hidden"])


# ----------------------------------------------------------------------------
# Blocks. Attribute names are the Rust struct fields (= exported names).
# ----------------------------------------------------------------------------
def xavier_linear(i, o):
    """gvt.rs `linear`: Initializer::XavierUniform { gain: 1 } (Burn sizes the bias's
    bound with the weight's fan-in and fan-out too)."""
    lin = nn.Linear(i, o)
    bound = math.sqrt(6.0 / (i + o))
    with torch.no_grad():
        lin.weight.uniform_(-bound, bound)
        lin.bias.uniform_(-bound, bound)
    return lin


def masked_softmax_attention(qh, kh, vh, key_mask, lag=None):
    """attention.rs forward_banded / gvt.rs CrossLayer::attend (no band there):
    q/k/v [N, h, L, d], key_mask [N, Lk] or None -> (context [N, h, Lq, d], weights).
    The masks are added to the scores in the Rust order: key_mask (1 real, 0 padding)
    -> + (m - 1) * 1e9 as [N, 1, 1, Lk]; lag (int tensor [N] or [1], MulT's band) ->
    query i sees keys j <= i + lag: + (allowed - 1) * 1e9 as [len(lag), 1, Lq, Lk]
    (one lag broadcasts over the batch)."""
    n, _, lq, d = qh.shape
    lk = kh.shape[2]
    scores = qh.matmul(kh.transpose(2, 3)) / math.sqrt(d)
    if key_mask is not None:
        scores = scores + ((key_mask - 1.0) * 1e9).reshape(n, 1, 1, lk)
    if lag is not None and lag.numel() > 0:
        i = torch.arange(lq, device=scores.device).reshape(1, lq, 1)
        j = torch.arange(lk, device=scores.device).reshape(1, 1, lk)
        allowed = (j <= i + lag.reshape(-1, 1, 1)).to(scores.dtype)
        scores = scores + ((allowed - 1.0) * 1e9).reshape(lag.numel(), 1, lq, lk)
    weights = torch.softmax(scores, dim=3)
    return weights.matmul(vh), weights


class MaskedAttention(MultiHeadAttention):
    """attention.rs MultiHeadAttention (query / key / value / output, d -> d) with
    `forward_masked(q, kv, key_mask, causal)` and `forward_banded(q, kv, key_mask,
    lag)`: the explicit path, -1e9 at padded keys (and outside the band). GVT uses
    forward_masked without causal; MulT's layers forward_banded."""

    def forward_banded(self, q, kv, key_mask=None, lag=None):
        """q [N, Lq, C], kv [N, Lk, C] -> (context [N, Lq, C], weights [N, h, Lq, Lk])."""
        n, lq, c = q.shape
        query, key, value = self.project_heads(q, kv)
        ctx, weights = masked_softmax_attention(query, key, value, key_mask, lag)
        return self.output(ctx.transpose(1, 2).reshape(n, lq, c)), weights

    def forward_masked(self, q, kv, key_mask=None, causal=False):
        """causal: one lag Lk - Lq for the batch (the sequences' ends aligned)."""
        lag = torch.tensor([kv.shape[1] - q.shape[1]], device=q.device) if causal else None
        return self.forward_banded(q, kv, key_mask, lag)


class FrameCnn(nn.Module):
    """sequence.rs FrameCnn: each frame's channels standardised (mean, sqrt of the
    biased variance + 1e-3), three 3x3 stride-2 convs (padding 1) c, 2c, 4c with GELU,
    global average: clip [B, L, 3, H, W] -> [B, L, 4c]."""

    def __init__(self, c):
        super().__init__()
        self.convs = nn.ModuleList([nn.Conv2d(i, o, 3, stride=2, padding=1)
                                    for i, o in [(3, c), (c, 2 * c), (2 * c, 4 * c)]])

    def maps(self, clip):
        b, l, ch, h, w = clip.shape
        frames = clip.reshape(b * l, ch, h * w)
        centred = frames - frames.mean(2, keepdim=True)
        std = centred.pow(2).mean(2, keepdim=True).sqrt() + 1e-3
        x = (centred / std).reshape(b * l, ch, h, w)
        for conv in self.convs:
            x = F.gelu(conv(x))
        return x

    def forward(self, clip):
        b, l = clip.shape[:2]
        m = self.maps(clip)
        d = m.shape[1]
        return m.reshape(b * l, d, -1).mean(2).reshape(b, l, d)


def positions(l, d, device=None):
    """sequence.rs positions: [1, L, d] sinusoids, computed in f32 as the Rust loop."""
    i = torch.arange(d)
    expo = ((2 * (i // 2)).to(torch.float32) / float(d))
    rate = 1.0 / torch.pow(torch.tensor(10000.0, dtype=torch.float32), expo)
    a = torch.arange(l, dtype=torch.float32).reshape(l, 1) * rate.reshape(1, d)
    v = torch.where((i % 2 == 0).reshape(1, d), torch.sin(a), torch.cos(a))
    return v.reshape(1, l, d).to(device)


def last_step(x, mask=None):
    """sequence.rs last_step: each sample's last real step, x [B, L, d] -> [B, d] (one
    step or no mask: the last position; a sample with no real step: zeros)."""
    b, l, d = x.shape
    if l == 1:
        return x.reshape(b, d)
    if mask is None:
        return x[:, l - 1]
    nxt = torch.cat([mask[:, 1:], mask.new_zeros(b, 1)], 1)
    pick = (mask * (1.0 - nxt)).reshape(b, l, 1)
    return (x * pick).sum(1)


class TemporalConv(nn.Module):
    """gvt.rs TemporalConv: a Conv1d over [B, L, C] with explicit padding (p, p);
    padded steps zeroed first; the output mask as the Rust narrows it."""

    def __init__(self, i, o, kernel, padding):
        super().__init__()
        self.conv = nn.Conv1d(i, o, kernel, padding=padding)
        self.kernel, self.padding = kernel, padding  # usize fields: not exported

    def forward(self, x, mask=None):
        b, l, _ = x.shape
        if mask is not None:
            x = x * mask.reshape(b, l, 1)
        y = self.conv(x.transpose(1, 2)).transpose(1, 2)
        out = y.shape[1]
        if mask is not None:
            ext = (torch.cat([mask.new_ones(b, 2 * self.padding), mask], 1)
                   if self.padding > 0 else mask)
            mask = ext[:, self.kernel - 1:self.kernel - 1 + out]
        return y, mask


class SelfBlock(nn.Module):
    """gvt.rs SelfBlock: pre-LN masked self-attention, then a 2x feed-forward."""

    def __init__(self, d, heads, dropout):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, eps=1e-5)
        self.attention = MaskedAttention(d, heads)
        self.norm2 = nn.LayerNorm(d, eps=1e-5)
        self.mlp = Mlp(d, 2)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x, mask=None):
        h = self.norm1(x)
        a, _ = self.attention.forward_masked(h, h, mask)
        x = x + self.dropout(a)
        return x + self.dropout(self.mlp(self.norm2(x)))


class CrossLayer(nn.Module):
    """gvt.rs CrossLayer: LayerNorm on q, k, v separately; q, k projected to the value
    width dv, split over the heads; residual through a projection where dq != dv."""

    def __init__(self, dq, dk, dv, heads, dropout):
        super().__init__()
        self.norm_q = nn.LayerNorm(dq, eps=1e-5)
        self.norm_k = nn.LayerNorm(dk, eps=1e-5)
        self.norm_v = nn.LayerNorm(dv, eps=1e-5)
        self.query = xavier_linear(dq, dv)
        self.key = xavier_linear(dk, dv)
        self.value = xavier_linear(dv, dv)
        self.output = xavier_linear(dv, dv)
        self.residual = xavier_linear(dq, dv) if dq != dv else None
        self.norm_mlp = nn.LayerNorm(dv, eps=1e-5)
        self.mlp = Mlp(dv, 2)
        self.dropout = nn.Dropout(dropout)
        self.heads = heads

    def attend(self, q, k, v, key_mask=None):
        b, lq, _ = q.shape
        lk = k.shape[1]
        d = self.value.out_features
        h, hd = self.heads, d // self.heads

        def split(x, l):
            return x.reshape(b, l, h, hd).transpose(1, 2)

        qh = split(self.query(self.norm_q(q)), lq)
        kh = split(self.key(self.norm_k(k)), lk)
        vh = split(self.value(self.norm_v(v)), lk)
        ctx, weights = masked_softmax_attention(qh, kh, vh, key_mask)
        return self.output(ctx.transpose(1, 2).reshape(b, lq, d)), weights

    def forward(self, q, k, v, key_mask=None):
        attended, weights = self.attend(q, k, v, key_mask)
        base = self.residual(q) if self.residual is not None else q
        x = base + self.dropout(attended)
        return x + self.dropout(self.mlp(self.norm_mlp(x))), weights


class CrossTransformer(nn.Module):
    """gvt.rs CrossTransformer: CMA_{src -> dst}; layer 0 queries at width dq, later
    layers at dv (the previous output); keys and values the same in every layer."""

    def __init__(self, dq, dk, dv, n, heads, dropout):
        super().__init__()
        self.layers = nn.ModuleList([CrossLayer(dq if i == 0 else dv, dk, dv, heads, dropout)
                                     for i in range(n)])

    def forward(self, query, keys, values, key_mask=None):
        x, last = query, None
        for layer in self.layers:
            x, last = layer(x, keys, values, key_mask)
        return x, last


class Branch(nn.Module):
    """gvt.rs Branch: one modality's path before fusion."""

    def __init__(self, c, vision):
        super().__init__()
        dv, dt = c["conv_channels"]
        own, other = (dv, dt) if vision else (dt, dv)
        cross = c["modality"] == "both" and c["cross_modal"]
        images = vision or c["tactile_format"] == "images"
        inp = extracted(c, vision)

        def conv(o):
            return TemporalConv(inp, o, c["conv_kernel"], c["conv_padding"])

        self.cnn = FrameCnn(c["cnn_channels"]) if images else None
        self.taxel_mlp = (xavier_linear(max(c["tactile_width"], 1), c["taxel_hidden"])
                          if not images and c["taxel_hidden"] > 0 else None)
        self.own = conv(own)
        self.to_other = conv(other) if cross else None
        self.fuse_specific = bool(c["modal_specific"] or not cross)
        self.specific = nn.ModuleList(
            [SelfBlock(own, c["heads"], c["dropout"]) for _ in range(c["specific_layers"])]
            if self.fuse_specific else [])
        self.cross = (CrossTransformer(own, own, other, c["cross_layers"], c["heads"],
                                       c["dropout"]) if cross else None)
        self.fusion = nn.ModuleList([SelfBlock(fused(c, vision), c["fusion_heads"], c["dropout"])
                                     for _ in range(c["fusion_layers"])])

    def features(self, x):
        """gvt.rs Gvt::features: the CNN per frame for clips, the series as it is."""
        return self.cnn(x) if self.cnn is not None else x

    def project(self, features, mask):
        """Branch::project -> (own + positions, to_other + positions or None, mask)."""
        if self.taxel_mlp is not None:
            features = F.relu(self.taxel_mlp(features))
        own, out_mask = self.own(features, mask)
        _, l, d = own.shape
        to_other = None
        if self.to_other is not None:
            y = self.to_other(features, mask)[0]
            to_other = y + positions(l, y.shape[2], y.device)
        return own + positions(l, d, own.device), to_other, out_mask


class Gvt(nn.Module):
    """gvt.rs Gvt (GvtConfig::init / Gvt::forward)."""

    def __init__(self, c):
        super().__init__()
        c = normalise_config(c)
        err = validate(c)
        if err:
            raise ValueError(f"invalid gvt configuration: {err}")
        self.c = c
        self.vision = Branch(c, True) if has_vision(c) else None
        self.tactile = Branch(c, False) if has_tactile(c) else None
        self.fc1 = xavier_linear(fused_width(c), c["fc_hidden"])
        self.fc2 = xavier_linear(c["fc_hidden"], 2)
        self.dropout = nn.Dropout(c["dropout"])

    def forward(self, vision=None, tactile=None, vision_mask=None, tactile_mask=None,
                keep_attention=False):
        """vision [B, Lv, 3, H, W], tactile [B, Lt, C] or [B, Lt, 3, H, W], masks [B, L]
        -> slip logits [B, 2] (and, keep_attention, [(name, weights [B, h, Lq, Lk])])."""
        paths = [(self.vision, "vision", vision, vision_mask),
                 (self.tactile, "tactile", tactile, tactile_mask)]
        projected = []
        for branch, _, x, m in paths:
            projected.append(branch.project(branch.features(x), m)
                             if branch is not None and x is not None else None)
        out, attention = [], []
        for i, ((branch, name, _, _), mine) in enumerate(zip(paths, projected)):
            if branch is None or mine is None:
                continue
            own, _, mask = mine
            specific = own
            for block in branch.specific:
                specific = block(specific, mask)
            parts = [specific] if branch.fuse_specific else []
            other = projected[1 - i]
            if branch.cross is not None and other is not None and other[1] is not None:
                y, w = branch.cross(own, other[1], other[0], other[2])
                parts.append(y)
                if w is not None and keep_attention:
                    attention.append((f"cross.{paths[1 - i][1]}_to_{name}", w))
            h = torch.cat(parts, 2)
            for block in branch.fusion:
                h = block(h, mask)
            out.append(last_step(h, mask))
        joint = torch.cat(out, 1)
        logits = self.fc2(self.dropout(F.relu(self.fc1(joint))))
        return (logits, attention) if keep_attention else logits

    def check(self, vision=None, tactile=None, vision_mask=None, tactile_mask=None):
        """Port of Gvt::check (Network::check): None, or the Rust message."""
        c = self.c
        for name, x, m in [("vision", vision, vision_mask), ("tactile", tactile, tactile_mask)]:
            if x is None:
                continue
            shortest = int(round(m.sum(1).min().item())) if m is not None else x.shape[1]
            if conv_len(c, shortest) == 0:
                return (f"{name}: expected at least "
                        f"{max(c['conv_kernel'] - 2 * c['conv_padding'], 0)} steps a sample "
                        f"(the Conv1D kernel {c['conv_kernel']} with padding "
                        f"{c['conv_padding']}), found a sample of {shortest}")
        if c["tactile_format"] != "taxels" or not has_tactile(c) or tactile is None:
            return None
        if tactile.shape[-1] != c["tactile_width"]:
            return (f"tactile: expected {c['tactile_width']} channels a step, as in training, "
                    f"found {list(tactile.shape)}")
        return None


# ----------------------------------------------------------------------------
# Exports, probes, inputs
# ----------------------------------------------------------------------------
def model_from_export(path):
    """A `vitac export` file -> (config, model with its weights, strict load)."""
    c, model, _ = load_export(path, "gvt", normalise_config, Gvt)
    return c, model


def probe_inputs(tensors):
    """A probe's tensors -> the forward's keyword arguments."""
    known = {"vision", "vision.mask", "tactile", "tactile.mask"}
    inputs = {k: v for k, v in tensors.items() if not k.startswith("logits.")}
    unknown = [k for k in inputs if k not in known]
    if unknown:
        raise ValueError(f"inputs {unknown} are not GVT's")
    return dict(vision=inputs.get("vision"), tactile=inputs.get("tactile"),
                vision_mask=inputs.get("vision.mask"), tactile_mask=inputs.get("tactile.mask"))


def run_probe(model, path):
    """Runs a `vitac export --probe` file's inputs (masks included) through `model` (eval,
    no grad); -> {head: (max |logit difference|, max |probe logit|, shape)}."""
    tensors, _ = read_safetensors(path)
    x = probe_inputs(tensors)
    err = model.check(**x)
    if err:
        raise ValueError(f"{path}: {err}")
    model.eval()
    with torch.no_grad():
        logits = model(**x)
    heads = {k[len("logits."):]: v for k, v in tensors.items() if k.startswith("logits.")}
    if list(heads) != ["slip"]:
        raise ValueError(f"{path}: heads {list(heads)}, expected slip")
    ref = heads["slip"]
    assert tuple(logits.shape) == tuple(ref.shape), (logits.shape, ref.shape)
    return {"slip": ((logits - ref).abs().max().item(), ref.abs().max().item(),
                     tuple(ref.shape))}


def random_inputs(c, b, gen=None, lengths=None):
    """bench.rs random_batch: every input U(0, 1) at the task's full lengths, all-ones
    masks (variable-length inputs). lengths=(lv, lt): real lengths per sample (lists),
    padded at the end, masks to match."""
    def mask(full, real):
        real = real if real is not None else [full] * b
        return torch.tensor([[float(i < r) for i in range(full)] for r in real])

    lv, lt = lengths if lengths is not None else (None, None)
    x = {}
    if has_vision(c):
        w, h = c["vision_size"]
        x["vision"] = torch.rand(b, c["vision_frames"], 3, h, w, generator=gen)
        x["vision_mask"] = mask(c["vision_frames"], lv)
    if has_tactile(c):
        if c["tactile_format"] == "taxels":
            x["tactile"] = torch.rand(b, c["tactile_steps"], max(c["tactile_width"], 1),
                                      generator=gen)
        else:
            w, h = c["tactile_size"]
            x["tactile"] = torch.rand(b, c["tactile_steps"], 3, h, w, generator=gen)
        x["tactile_mask"] = mask(c["tactile_steps"], lt)
    return x


# ----------------------------------------------------------------------------
# Reporting
# ----------------------------------------------------------------------------
def count_params(m):
    """Burn's num_params (no running statistics in GVT)."""
    return sum(p.numel() for p in m.parameters())


def params_by_part(m):
    parts = {}
    for name, p in m.named_parameters():
        bits = name.split(".")
        key = bits[0] if bits[0] in ("fc1", "fc2") else f"{bits[0]}.{bits[1]}"
        parts[key] = parts.get(key, 0) + p.numel()
    return parts


def count_flops(model, x):
    return harness_count_flops(model, x, lambda m, x: m(**x))


def describe(c, model):
    dv, dt = c["conv_channels"]
    print(f"GVT-Transformer (vitac layout), modality {c['modality']}, tactile "
          f"{c['tactile_format']}, modal_specific {c['modal_specific']}, cross_modal "
          f"{c['cross_modal']}")
    for vision, name in [(True, "vision"), (False, "tactile")]:
        b = model.vision if vision else model.tactile
        if b is None:
            continue
        steps = c["vision_frames"] if vision else c["tactile_steps"]
        if b.cnn is not None:
            size = c["vision_size"] if vision else c["tactile_size"]
            ext = f"CNN {size[0]}x{size[1]} -> {extracted(c, vision)}"
        elif b.taxel_mlp is not None:
            ext = f"taxel MLP {max(c['tactile_width'], 1)} -> {c['taxel_hidden']}"
        else:
            ext = f"taxels as they are ({extracted(c, vision)} channels)"
        own = dv if vision else dt
        print(f"  {name}: {steps} steps, {ext}; Conv1D k{c['conv_kernel']} p"
              f"{c['conv_padding']} -> {conv_len(c, steps)} steps x {own}"
              + (f" (+ to the other width {dt if vision else dv})" if b.to_other is not None
                 else "")
              + f"; specific {len(b.specific)} x {own}/{c['heads']} heads"
              + (f"; cross {len(b.cross.layers)} x -> {dt if vision else dv}"
                 if b.cross is not None else "")
              + f"; fusion {len(b.fusion)} x {fused(c, vision)}/{c['fusion_heads']} heads")
    print(f"  head: FC({fused_width(c)}, {c['fc_hidden']}) -> ReLU -> FC({c['fc_hidden']}, 2), "
          f"dropout {c['dropout']}")


def bench(c, args):
    # Inference at batch 1 and a training step at batch 8 (mirror_harness.bench_protocol).
    y = torch.tensor([i % 2 for i in range(8)])
    return bench_protocol(args, lambda: Gvt(c), lambda b: random_inputs(c, b),
                          lambda f, x: f(**x).numpy(),  # host read, as bench.rs's host_logits
                          lambda m, x: F.cross_entropy(m(**x), y))


# ----------------------------------------------------------------------------
# Self-test: ports of the Rust unit tests of gvt.rs (and the parts of attention.rs
# and sequence.rs GVT relies on), and checks of the mirror's own parts.
# ----------------------------------------------------------------------------
def fitted(c, width):
    """gvt.rs tests' `fitted`: fit_to_data with a tactile shape [steps, width]."""
    c = normalise_config(c)
    if c["tactile_format"] == "taxels":
        c["tactile_width"] = width
    return c


def selftest():
    torch.manual_seed(0)
    d1, d0, small = (normalise_config(PRESETS[k]) for k in ("d1", "d0", "small"))
    # The presets' parameter counts are the Rust model's (`vitac export`, 8 taxel channels).
    for name, n in PROJECT_PARAMS.items():
        got = count_params(Gvt(fit_bench(PRESETS[name])))
        assert got == n, f"{name}: {got:,} parameters, vitac has {n:,}"
    with torch.no_grad():
        # presets_and_every_ablation_give_two_logits
        assert fused_width(fitted(d1, 96)) == 192 and fused_width(d0) == 256
        sm = fitted(small, 96)
        for modality in ["both", "vision", "tactile"]:
            for spec, cross in [(True, True), (False, True), (True, False)]:
                if not spec and modality != "both":
                    continue  # refused (an_ablation_without_its_part_is_refused)
                c = dict(sm, modality=modality, modal_specific=spec, cross_modal=cross)
                assert validate(c) is None, validate(c)
                logits, att = Gvt(c).eval()(**random_inputs(c, 2), keep_attention=True)
                assert tuple(logits.shape) == (2, 2), (modality, spec, cross)
                assert len(att) == (2 if modality == "both" and cross else 0)
        odd = dict(sm, modality="vision", fusion_heads=3)
        assert "fusion_heads = 3" in validate(odd), validate(odd)
        bare = dict(sm, specific_layers=0)
        assert tuple(Gvt(bare).eval()(**random_inputs(bare, 2)).shape) == (2, 2)
        for c in [fitted(d1, 96), d0]:
            assert tuple(Gvt(c).eval()(**random_inputs(c, 1)).shape) == (1, 2)
        # Both ablations off: refused, as validate says.
        assert "cannot both be off" in validate(dict(sm, modal_specific=False,
                                                     cross_modal=False))
        # The ablations' layouts: no modal-specific layers with cross-modal on (the
        # specific sequence is not fused), and no cross or to_other without it.
        m = Gvt(dict(sm, modal_specific=False))
        assert len(m.vision.specific) == 0 and not m.vision.fuse_specific
        assert m.fc1.in_features == 16 + 32
        m = Gvt(dict(sm, cross_modal=False))
        assert m.vision.cross is None and m.vision.to_other is None
        assert m.fc1.in_features == 32 + 16
        # an_ablation_without_its_part_is_refused
        assert "both modalities" in validate(dict(sm, modality="tactile", modal_specific=False))

        # cross_attention_with_one_key_returns_its_value
        layer = CrossLayer(6, 4, 8, 2, 0.0).eval()
        q, k, v = torch.randn(1, 3, 6), torch.randn(1, 1, 4), torch.randn(1, 1, 8)
        attended, w = layer.attend(q, k, v)
        assert (w - 1).abs().max() < 1e-6
        expected = layer.output(layer.value(layer.norm_v(v)))  # [1, 1, 8]
        assert _close(attended, expected.expand(1, 3, 8)) < 1e-5

        # padding_does_not_change_the_logits (kernel 1 / padding 0, kernel 2 / padding 1)
        for base in [small, dict(small, conv_kernel=2, conv_padding=1)]:
            c = fitted(base, 12)
            m = Gvt(c).eval()
            real_v, real_t = torch.rand(1, 3, 3, 24, 32), torch.randn(1, 7, 12)
            pad_v, pad_t = torch.rand(1, 2, 3, 24, 32), 20.0 + 20.0 * torch.rand(1, 4, 12)

            def mask(real, full):
                return torch.tensor([[float(i < real) for i in range(full)]])

            a = m(real_v, real_t)
            padded = dict(vision=torch.cat([real_v, pad_v], 1),
                          tactile=torch.cat([real_t, pad_t], 1))
            bb = m(**padded, vision_mask=mask(3, 5), tactile_mask=mask(7, 11))
            assert _close(a, bb) < 1e-4, (a, bb)
            u = m(**padded)  # without its masks the padding changes them
            assert _close(a, u) > 1e-3
            # An all-ones mask is no mask.
            assert _close(m(real_v, real_t, mask(3, 3), mask(7, 7)), a) < 1e-6

        # samples_shorter_than_the_kernel_are_refused
        c = dict(fitted(small, 12), conv_kernel=2)
        m = Gvt(c)
        x = random_inputs(c, 2)
        assert m.check(**x) is None
        x["vision_mask"] = torch.tensor([[1.0] * 5, [1.0, 0, 0, 0, 0]])
        assert "a sample of 1" in m.check(**x), m.check(**x)
        assert "channels a step" in m.check(vision=x["vision"], tactile=torch.rand(2, 11, 8))

        # TemporalConv's mask: output i real iff its last input is before the end plus the
        # right padding; an unpadded sample's real outputs are the padded one's.
        for k, p in [(1, 0), (2, 0), (3, 1), (1, 1), (2, 2)]:
            tc = TemporalConv(4, 5, k, p)
            xr = torch.randn(1, 6, 4)
            yr, _ = tc(xr, torch.ones(1, 6))
            xp = torch.cat([xr, 100 * torch.randn(1, 3, 4)], 1)
            yp, mp = tc(xp, torch.tensor([[1.0] * 6 + [0.0] * 3]))
            n_real = int(mp.sum().item())
            assert n_real == conv_len(dict(conv_kernel=k, conv_padding=p), 6), (k, p)
            assert mp[0, :n_real].eq(1).all() and mp[0, n_real:].eq(0).all()
            assert _close(yp[:, :n_real], yr) < 1e-5, (k, p)

        # sequence.rs last_step and positions
        x = torch.randn(3, 4, 2)
        msk = torch.tensor([[1.0, 1, 0, 0], [1.0, 1, 1, 1], [1.0, 0, 0, 0]])
        assert _close(last_step(x, msk), torch.stack([x[0, 1], x[1, 3], x[2, 0]])) == 0
        assert _close(last_step(x, None), x[:, 3]) == 0
        pe = positions(3, 6)
        assert tuple(pe.shape) == (1, 3, 6) and _close(pe[0, 0], torch.tensor(
            [0.0, 1.0, 0.0, 1.0, 0.0, 1.0])) < 1e-7
        assert abs(pe[0, 2, 2].item() - math.sin(2 / 10000 ** (2 / 6))) < 1e-6

        # FrameCnn: per-frame standardisation makes it blind to gain and offset.
        cnn = FrameCnn(4)
        clip = torch.rand(2, 3, 3, 24, 32)
        assert tuple(cnn(clip).shape) == (2, 3, 16)
        assert _close(cnn(clip * 0.5 + 0.2), cnn(clip)) < 1e-3

        # Masked attention: padded keys get exactly zero weight, real outputs unchanged.
        attn = MaskedAttention(8, 2)
        real = torch.randn(1, 5, 8)
        padded = torch.cat([real, 50 + 40 * torch.rand(1, 3, 8)], 1)
        mk = torch.tensor([[1.0] * 5 + [0.0] * 3])
        plain, _ = attn.forward_masked(real, real)
        masked, w = attn.forward_masked(padded, padded, mk)
        assert _close(plain, masked[:, :5]) < 1e-5 and w[..., 5:].eq(0).all()

    # gradients_flow_through_both_branches (unequal, padded lengths)
    c = fitted(small, 12)
    m = Gvt(c).train()
    x = random_inputs(c, 2, lengths=([4, 4], [9, 9]))
    x["tactile"] = torch.randn(2, 11, 12)
    loss = m(**x).pow(2).sum()
    loss.backward()
    for name, p in [("vision conv1d", m.vision.own.conv.weight),
                    ("tactile conv1d", m.tactile.own.conv.weight),
                    ("tactile to vision conv1d", m.tactile.to_other.conv.weight),
                    ("vision cnn", m.vision.cnn.convs[0].weight)]:
        assert p.grad is not None and p.grad.abs().sum() > 0, f"{name}: no gradient"

    # small_model_overfits_32_windows (lengths 3-5 frames and 7-11 taxel steps, masked)
    torch.manual_seed(1)
    c = dict(fitted(small, 12), dropout=0.0)
    m = Gvt(c).train()
    n = 32

    def lens(full, short):
        return [full - (k % (short + 1)) for k in range(n)]

    x = random_inputs(c, n, lengths=(lens(5, 2), lens(11, 4)))
    x["tactile"] = torch.randn(n, 11, 12)
    labels = torch.tensor([(i * 7 // 3) % 2 for i in range(n)])
    opt = torch.optim.Adam(m.parameters(), lr=3e-3, eps=1e-5)  # burn AdamConfig defaults
    for _ in range(200):
        opt.zero_grad()
        loss = F.cross_entropy(m(**x), labels)
        loss.backward()
        opt.step()
    with torch.no_grad():
        correct = (m(**x).argmax(1) == labels).sum().item()
    assert correct == n, f"fits {correct} of {n} (loss {loss.item()})"

    # Every switch builds and runs in train mode, and every parameter gets a gradient.
    variants = [dict(), dict(modality="vision"), dict(modality="tactile"),
                dict(modal_specific=False), dict(cross_modal=False),
                dict(tactile_format="images"), dict(taxel_hidden=16),
                dict(conv_kernel=2, conv_padding=1), dict(specific_layers=0),
                dict(cross_layers=2, fusion_layers=2, conv_channels=(24, 12), heads=4,
                     fusion_heads=4, taxel_change=False)]
    for kw in variants:
        cc = dict(fitted(small, 8), **kw)
        mm = Gvt(cc).train()
        xx = random_inputs(cc, 3, lengths=([5, 4, 3], [11, 8, 6]))
        F.cross_entropy(mm(**xx), torch.tensor([0, 1, 0])).backward()
        unused = [k for k, p in mm.named_parameters() if p.grad is None]
        assert not unused, f"{kw}: unused parameters {unused}"

    # safetensors round trip, strict names.
    import tempfile
    c = dict(fitted(small, 8), taxel_hidden=8, cross_layers=2)
    m = Gvt(c).eval()
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "m.safetensors")
        cfg = {"model": "gvt", **{k: (list(v) if isinstance(v, tuple) else v)
                                  for k, v in normalise_config(c).items()}}
        write_safetensors(path, m.state_dict(),
                          {"vitac.model": "gvt", "vitac.config": json.dumps(cfg)})
        c2, m2 = model_from_export(path)
        assert c2 == normalise_config(c)
        x = random_inputs(c, 2, lengths=([5, 3], [11, 6]))
        with torch.no_grad():
            assert _close(m(**x), m2.eval()(**x)) == 0.0
        names = set(m.state_dict())
        assert "tactile.cross.layers.0.residual.weight" in names
        assert "tactile.cross.layers.1.residual.weight" not in names  # widths agree there
        assert "tactile.taxel_mlp.weight" in names and "tactile.cnn.convs.0.weight" not in names
    print("selftest ok: ports of the gvt.rs unit tests (ablations, one-key cross-attention, "
          "padding, short samples, gradients, overfitting 32 windows), parameter counts of "
          "d1 / d0 / small, the masks, every switch, safetensors round trip")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_args(ap, sorted(PRESETS), "small",
             threads_help="torch intra-op threads (vitac bench: rayon threads = cores)",
             compile_mode_help="torch.compile mode (default / reduce-overhead / "
             "max-autotune)")
    args = ap.parse_args()
    set_threads(args)
    if args.selftest:
        selftest()
        return
    check_weights_args(ap, args)

    torch.manual_seed(0)
    if args.weights:
        c, model = model_from_export(args.weights)
        label = os.path.basename(args.weights)
        file_values = sum(t.numel() for t in read_safetensors(args.weights)[0].values())
    else:
        # As `vitac bench`: taxel presets fitted to the synthetic 8 channels (unless set).
        base = PRESETS[args.preset]
        if not any(s.startswith("tactile_width=") for s in args.set):
            base = fit_bench(apply_sets(base, [s for s in args.set
                                               if s.startswith("tactile_format=")]))
        c = apply_sets(base, args.set)
        model = Gvt(c)
        label = args.preset
        file_values = None
    params = count_params(model)
    out = {"preset": label, "params": params}
    log = quiet_log(args)

    if not args.json_only:
        describe(c, model)
    pp = params_by_part(model)
    log("parameters by part: " + ", ".join(f"{k} {v:,}" for k, v in pp.items()))
    proj = (PROJECT_PARAMS.get(label) if not args.set and not args.weights else None)
    rc = log_params(log, params, proj, label, file_values)

    if args.probe:
        res = run_probe(model, args.probe)
        for head, (diff, mag, shape) in res.items():
            log(probe_line(args.probe, head, diff, mag, shape, args.tol))
            out["probe_max_abs_diff"] = diff
            out["probe_max_abs_logit"] = mag
            if diff > args.tol:
                rc = 1

    # Shapes / check: one forward at batch 2 with unequal lengths, attention maps.
    shortest = max(c["conv_kernel"] - 2 * c["conv_padding"], 1)
    lv = [c["vision_frames"], max(shortest, c["vision_frames"] - 1)]
    lt = [c["tactile_steps"], max(shortest, c["tactile_steps"] - 2)]
    with torch.no_grad():
        logits, att = model.eval()(**random_inputs(c, 2, lengths=(lv, lt)), keep_attention=True)
    assert logits.shape == (2, 2), logits.shape
    log(f"forward ok: logits {tuple(logits.shape)} (lengths vision {lv}, tactile {lt}), "
        f"{len(att)} cross-attention maps"
        + (" " + ", ".join(f"{n} {tuple(w.shape)}" for n, w in att) if att else ""))

    report_flops(args, log, out, vitac_flops(c),
                 lambda: count_flops(model, random_inputs(c, 1)))

    if args.bench:
        check_busy(out)
        r = bench(c, args)
        out.update(r)
        log_bench(log, r)
    finish(out, rc, "explicit")


if __name__ == "__main__":
    main()
