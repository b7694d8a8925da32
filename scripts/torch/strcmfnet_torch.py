#!/usr/bin/env python3
"""STR-CMFNet exactly as vitac builds it, in PyTorch: a mirror to check and time against.

Mirrors, module for module, crates/vitac-models/src/models/str_cmfnet.rs and the
blocks in crates/vitac-models/src/nn/ (attention.rs, space_time.rs, mlp.rs,
patch.rs, frm.rs, cross_modal.rs) at Burn 0.22.1, and `vitac bench`
(crates/vitac/src/bench.rs): the same parameter shapes and names (so the same
count, and `vitac export` files load with load_state_dict(strict=True)), the same
operator sequence, the same inputs, the same timing protocol.

Usage (a venv outside the repo with `pip install torch numpy`; nothing else):
  python strcmfnet_torch.py --preset small                # layout, params, FLOPs
  python strcmfnet_torch.py --preset micro --set pool_norm=batch --set head_hidden=16
  python strcmfnet_torch.py --weights RUN.safetensors --probe PROBE.safetensors
  python strcmfnet_torch.py --preset paper --bench --threads 2
  python strcmfnet_torch.py --selftest                    # ports of the Rust unit tests
Options: --set KEY=VALUE (a config field, value JSON or a string, as `vitac train
  --set`; repeatable), --weights FILE (a `vitac export RUN --safetensors FILE`: the
  model is built from the file's `vitac.config` metadata, not from --preset),
  --probe FILE (the `--probe` file of the same export: its inputs are run through the
  loaded model in eval mode and the logits compared with `logits.<head>`; exit status
  1 if the largest difference exceeds --tol, default 1e-4), --runs N (batch-1 runs,
  default 100), --warmup N (default 10; vitac: 3), --train-steps N (timed steps
  after one discarded, default 20), --compile (torch.compile the inference model;
  eager runs are timed alternately in the same process and reported as b1_eager_*;
  training stays eager), --attention mirror|explicit|sdpa (see below), --sdpa
  (= --attention sdpa), --no-flops, --json-only.
The last line printed is one JSON object:
  {"preset", "params", "gflops", "b1_p50_ms", "b1_p99_ms", "train_b8_ms", ...}
  (with --probe also "probe_max_abs_diff" and "probe_max_abs_logit").
  gflops = FLOPs counted by torch.utils.flop_counter on one batch-1 forward
  (matmuls and convolutions, 2 per multiply-add; counted on the explicit attention
  path); gflops_vitac_formula = the port of StrCmfNetConfig::flops(), which
  `vitac bench` prints. The counted figure is higher by what the formula leaves
  out: the FRM's temporal MLP (4T -> max(4T, 8) -> 2T) and its second 1x1 conv
  (C/4 -> 2), and the head Linear(s).
  busy_before = fraction of the CPUs other processes kept busy during one second
  before timing; with a concurrent 2-thread job on 2 cores the --threads 2 numbers
  are inflated many times (OpenMP barriers), so compare only quiet runs.

Attention. MultiHeadAttention::forward_context (the space-time blocks) runs Burn's
fused attention kernel when nothing requires a gradient (inference) and the explicit
softmax(QK^T / sqrt(d)) V otherwise; the cross-modal fusion always takes the
explicit path (its weights are returned). `--attention mirror` (the default) does
the same: F.scaled_dot_product_attention in the space-time blocks at inference,
explicit elsewhere. `explicit`: explicit everywhere (the operator sequence of
earlier vitac versions); `sdpa`: fused everywhere, cross-modal fusion included
(NOT the mirror; its weight maps are not materialised). All three compute the same
function.

Inputs, as the Rust forward receives them (`Inputs`; what a probe holds): `vision`
[B, T, 3, H, W] and `tactile` [B, T, 3, H, W] in [0, 1] (camera / tactile frames,
(w, h) = vision_size / tactile_size), `force` [B, force_params] already
standardised by the engine with the run's training-set statistics (the model does
not normalise it). A missing stream input leaves that stream out; a missing force
is zeros, as in the Rust forward.

Timing protocol (bench.rs): batch 1, eval (dropout off), no autograd, logits read
back to the host each run, p50 / p99 = sorted[round((n - 1) q)]; training: fresh
model in train mode (dropout on the pooled sensor features), batch 8, labels
[0,1,2,0,1,2,0,1], cross-entropy, backward, AdamW(lr 1e-4, betas 0.9 / 0.999,
eps 1e-5 (Burn's default), weight decay 0.01), first step discarded, median =
sorted[n / 2]. Inputs: every input U(0, 1) (bench.rs random_batch), force included.

Not bit-identical with the Rust model (none of it changes shapes, counts or FLOPs):
  * Random initial values differ (other RNG); the distributions are the same
    (Kaiming-uniform bound 1/sqrt(fan_in) for Linear / Conv2d weights and biases,
    LayerNorm 1 / 0, BatchNorm 1 / 0 with running mean 0 / variance 1, position
    embeddings N(0, 0.02), frm_gate_bias filling the FRM's last biases).
  * Float rounding: the same operations in another order inside the kernels
    (matmul blocking, fused attention); logits agree to about 1e-6 relative.
  * The Rust forward always returns the cross-attention weight maps with the
    logits; here only with keep_attention=True (both compute them).
"""
import argparse
import json
import math
import os

import torch
import torch.nn as nn
import torch.nn.functional as F

from mirror_harness import (  # noqa: F401
    add_args, bench_protocol, check_busy, check_weights_args, _close, cpu_name, finish,
    load_export, log_bench, log_params, machine_busy, pct, probe_line, quiet_log,
    read_safetensors, set_fields, set_threads, write_safetensors)

# ----------------------------------------------------------------------------
# Configuration: StrCmfNetConfig, its serde names and defaults. Sizes are (w, h).
# ----------------------------------------------------------------------------
# StrCmfNetConfig::paper(): the paper as written.
PAPER = dict(
    frames=8,
    vision_size=(160, 120), vision_patch=(16, 12),
    tactile_size=(200, 150), tactile_patch=(20, 15),
    dims=(64, 128, 256, 512), heads=(2, 4, 8, 16), blocks=(2, 2, 2, 2),
    mlp_ratio=4,
    frm="full", **{"lambda": 0.5},
    cross_attention=True, shared_qkv=True, fusion_layers=4,
    modality="both",
    force_params=1,
    window="exploration",
    classes=3, dropout=0.1, head_hidden=0,
    frame_delta=False, delta_magnitude=False, delta_saturate=False, delta_gain=4.0,
    change_stem=0, frm_gate_bias=None,
    time_pooling="mean", pool_norm="token", head_stages=1,
)
# serde(default) of the fields that have one (a config JSON may lack them).
SERDE_DEFAULTS = dict(
    window="exploration", head_hidden=0, frame_delta=False, delta_magnitude=False,
    delta_saturate=False, delta_gain=4.0, change_stem=0, frm_gate_bias=None, time_pooling="mean",
    pool_norm="token", head_stages=4,
)
TUPLE_FIELDS = ("vision_size", "vision_patch", "tactile_size", "tactile_patch",
                "dims", "heads", "blocks")


def recipe(base):
    """StrCmfNetConfig::recipe: the project's switches on top of an architecture."""
    return dict(base, frame_delta=True, delta_magnitude=True, time_pooling="per-frame",
                head_stages=4)


PRESETS = {
    "small": dict(recipe(PAPER), vision_size=(80, 60), tactile_size=(100, 75),
                  dims=(32, 48, 64, 96), heads=(2, 2, 4, 4), blocks=(1, 1, 1, 1),
                  mlp_ratio=2),
    "paper": PAPER,
    "micro": dict(recipe(PAPER), frames=4, vision_size=(40, 30), vision_patch=(8, 6),
                  tactile_size=(40, 30), tactile_patch=(8, 6),
                  dims=(16, 16, 24, 24), heads=(2, 2, 2, 2), blocks=(1, 1, 1, 1),
                  mlp_ratio=2, dropout=0.0),
}
# Parameter counts of the Rust model (`vitac export` / `vitac bench`), for the
# comparison lines: small and paper as exported from runs of the current layout.
PROJECT_PARAMS = {"small": 800_802, "paper": 26_822_814}


def normalise_config(c):
    """A config dict (a preset, or the JSON of `vitac.config`) with every field, sizes as
    tuples, enum names checked; unknown fields are an error (as serde's would be for a
    typo in --set)."""
    c = dict(c)
    c.pop("model", None)  # the ModelConfig tag
    for k, v in SERDE_DEFAULTS.items():
        c.setdefault(k, v)
    missing = [k for k in PAPER if k not in c]
    extra = [k for k in c if k not in PAPER]
    if missing or extra:
        raise ValueError(f"config: missing fields {missing}, unknown fields {extra}")
    for k in TUPLE_FIELDS:
        c[k] = tuple(int(x) for x in c[k])
    enums = {"frm": ("full", "time-only", "space-only", "off"),
             "modality": ("both", "vision", "tactile"),
             "time_pooling": ("mean", "per-frame"),
             "pool_norm": ("token", "batch", "none"),
             "window": ("exploration", "through-lift")}
    for k, allowed in enums.items():
        if c[k] not in allowed:
            raise ValueError(f"config: {k} = {c[k]!r}, expected one of {allowed}")
    return c


def apply_sets(c, sets):
    """`--set key=value` (value JSON, else a string), applied in order."""
    return normalise_config(set_fields(c, sets, PAPER, "StrCmfNetConfig"))


def merged(n):  # patch.rs: ceil(n / 2)
    return (n + 1) // 2


def lambdas(c):
    return {"full": (c["lambda"], c["lambda"]), "time-only": (1.0, 0.0),
            "space-only": (0.0, 1.0), "off": (0.0, 0.0)}[c["frm"]]


def has_vision(c):
    return c["modality"] != "tactile"


def has_tactile(c):
    return c["modality"] != "vision"


def grid(c):
    size, patch = ((c["vision_size"], c["vision_patch"]) if has_vision(c)
                   else (c["tactile_size"], c["tactile_patch"]))
    return (size[0] // patch[0], size[1] // patch[1])


def read_stages(c):
    """Stages the head reads: s >= 4 - clamp(head_stages, 1, 4)."""
    return [s for s in range(4) if s >= 4 - min(max(c["head_stages"], 1), 4)]


def fusion_blocks(c):
    """Block indices preceded by a fusion layer (Rust f64::round: half away from zero)."""
    total = sum(c["blocks"])
    n = min(c["fusion_layers"], total)
    v = []
    for i in range(n):
        b = int(math.floor(i * total / n + 0.5))
        if not v or v[-1] != b:
            v.append(b)
    return v


def validate(c):
    """Port of StrCmfNetConfig::validate: None, or the Rust message."""
    if c["frames"] == 0:
        return "frames must be at least 1"
    for name in ("vision", "tactile"):
        size, patch = c[f"{name}_size"], c[f"{name}_patch"]
        if patch[0] == 0 or patch[1] == 0 or size[0] % patch[0] or size[1] % patch[1]:
            return (f"{name} frames of {size[0]}x{size[1]} do not split into "
                    f"{patch[0]}x{patch[1]} patches")
    if c["modality"] == "both":
        gv = (c["vision_size"][0] // c["vision_patch"][0],
              c["vision_size"][1] // c["vision_patch"][1])
        gt = (c["tactile_size"][0] // c["tactile_patch"][0],
              c["tactile_size"][1] // c["tactile_patch"][1])
        if gv != gt:
            return f"vision grid {gv} and tactile grid {gt} differ; rectification needs one grid"
    for s in range(4):
        if c["heads"][s] == 0 or c["dims"][s] % c["heads"][s]:
            return f"stage {s + 1}: dim {c['dims'][s]} is not divisible by {c['heads'][s]} heads"
        if c["blocks"][s] == 0:
            return f"stage {s + 1} has no blocks"
    total = sum(c["blocks"])
    if c["fusion_layers"] > total:
        return (f"fusion_layers = {c['fusion_layers']} needs at least that many blocks, and "
                f"blocks {list(c['blocks'])} has {total}")
    if not 1 <= c["head_stages"] <= 4:
        return f"head_stages must be 1 to 4, found {c['head_stages']}"
    if not 1 <= c["force_params"] <= 2:
        return f"force_params must be 1 or 2, found {c['force_params']}"
    if c["classes"] != 3:
        return f"classes must be 3 (slip / safe / over-force), found {c['classes']}"
    return None


def vitac_flops(c, parts=False):
    """Port of StrCmfNetConfig::flops() (MACs x 2, batch 1), optionally by part."""
    t = float(c["frames"])
    streams = float(has_vision(c) + has_tactile(c))
    gw, gh = grid(c)
    px = (c["vision_size"][0] * c["vision_size"][1] * has_vision(c)
          + c["tactile_size"][0] * c["tactile_size"][1] * has_tactile(c))
    embeds = 1.0 if not c["frame_delta"] else (3.0 if c["delta_magnitude"] else 2.0)
    p = {"embed": embeds * 2.0 * t * px * 3.0 * c["dims"][0],
         "blocks": 0.0, "cross": 0.0, "frm": 0.0, "merge": 0.0}
    if c["frame_delta"] and c["change_stem"] > 0:
        k = float(c["change_stem"])
        inp = 6.0 if c["delta_magnitude"] else 3.0
        p["embed"] += 2.0 * t * px * (inp * k + k * k + k * c["dims"][0])
    g = (gw, gh)
    fusion = fusion_blocks(c)
    block = 0
    for s in range(4):
        d = float(c["dims"][s])
        n = float(g[0] * g[1])

        def attn(tokens, length):
            return tokens * (4.0 * d * d + 2.0 * length * d)

        per_block = 2.0 * (attn(t * n, n) + attn(t * n, t)
                           + t * n * 2.0 * c["mlp_ratio"] * d * d)
        for _ in range(c["blocks"][s]):
            p["blocks"] += streams * per_block
            if c["modality"] == "both" and block in fusion:
                if c["cross_attention"]:
                    p["cross"] += 2.0 * 2.0 * attn(t * n, n) + 2.0 * 2.0 * t * n * 2.0 * d * d
                if c["frm"] != "off":
                    p["frm"] += 2.0 * t * n * 2.0 * d * max(d / 4.0, 4.0)
            block += 1
        if s < 3:
            nxt = (merged(g[0]), merged(g[1]))
            p["merge"] += streams * 2.0 * t * (nxt[0] * nxt[1]) * 4.0 * d * c["dims"][s + 1]
            g = nxt
    total = sum(p.values())
    return (total, p) if parts else total


# ----------------------------------------------------------------------------
# Blocks (nn/*.rs). Attribute names are the Rust struct fields (= exported names).
# ----------------------------------------------------------------------------
ATTENTION = "mirror"  # --attention: mirror | explicit | sdpa


def explicit_attention(q, k, v):
    """softmax(Q K^T / sqrt(d)) V -> (context, weights); q [N, h, Lq, d]."""
    scores = q.matmul(k.transpose(2, 3)) / math.sqrt(q.shape[-1])
    weights = torch.softmax(scores, dim=3)
    return weights.matmul(v), weights


class MultiHeadAttention(nn.Module):
    """attention.rs: separate query / key / value / output Linears (d -> d, bias)."""

    def __init__(self, dim, heads):
        super().__init__()
        assert heads > 0 and dim % heads == 0, f"dim {dim} is not divisible by {heads} heads"
        self.query = nn.Linear(dim, dim)
        self.key = nn.Linear(dim, dim)
        self.value = nn.Linear(dim, dim)
        self.output = nn.Linear(dim, dim)
        self.heads = heads

    def project_heads(self, q, kv):
        n, lq, c = q.shape
        lk = kv.shape[1]
        h, d = self.heads, c // self.heads
        return (self.query(q).reshape(n, lq, h, d).transpose(1, 2),
                self.key(kv).reshape(n, lk, h, d).transpose(1, 2),
                self.value(kv).reshape(n, lk, h, d).transpose(1, 2))

    def forward(self, q, kv):
        """Rust `forward`: q [N, Lq, C], kv [N, Lk, C] -> (context [N, Lq, C], weights
        [N, h, Lq, Lk]; None under --attention sdpa)."""
        n, lq, c = q.shape
        query, key, value = self.project_heads(q, kv)
        if ATTENTION == "sdpa":
            ctx, weights = F.scaled_dot_product_attention(query, key, value), None
        else:
            ctx, weights = explicit_attention(query, key, value)
        return self.output(ctx.transpose(1, 2).reshape(n, lq, c)), weights

    def forward_context(self, q, kv):
        """Rust `forward_context`: the fused kernel when nothing needs a gradient."""
        needs_grad = q.requires_grad or kv.requires_grad
        if ATTENTION == "explicit" or (ATTENTION == "mirror" and needs_grad):
            return self.forward(q, kv)[0]
        n, lq, c = q.shape
        query, key, value = self.project_heads(q, kv)
        ctx = F.scaled_dot_product_attention(query, key, value)
        return self.output(ctx.transpose(1, 2).reshape(n, lq, c))


class Mlp(nn.Module):
    """mlp.rs: dim -> dim*ratio -> GELU (exact, erf) -> dim."""

    def __init__(self, dim, ratio):
        super().__init__()
        self.fc1 = nn.Linear(dim, dim * ratio)
        self.fc2 = nn.Linear(dim * ratio, dim)
        self.act = nn.GELU()

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


def frame_tokens(x):  # [B, T, C, H, W] -> [B*T, H*W, C]
    b, t, c, h, w = x.shape
    return x.reshape(b * t, c, h * w).transpose(1, 2)


def from_frame_tokens(x, b, t, h, w):  # inverse of frame_tokens
    c = x.shape[2]
    return x.transpose(1, 2).reshape(b, t, c, h, w)


class SpaceTimeBlock(nn.Module):
    """space_time.rs: pre-norm divided attention (space per frame, then time per
    position), then the MLP; residuals; LayerNorm eps 1e-5 with bias."""

    def __init__(self, dim, heads, mlp_ratio):
        super().__init__()
        self.norm_space = nn.LayerNorm(dim, eps=1e-5)
        self.space = MultiHeadAttention(dim, heads)
        self.norm_time = nn.LayerNorm(dim, eps=1e-5)
        self.time = MultiHeadAttention(dim, heads)
        self.norm_mlp = nn.LayerNorm(dim, eps=1e-5)
        self.mlp = Mlp(dim, mlp_ratio)

    def forward(self, x, weights=False):
        """x [B, T, C, H, W] -> same; weights=True: (y, space maps, time maps), the
        Rust forward_with_weights (explicit path)."""
        b, t, c, h, w = x.shape

        def attend(a, n):
            if weights:
                ctx, wts = a(n, n)
                return ctx, wts
            return a.forward_context(n, n), None

        tokens = x.reshape(b * t, c, h * w).transpose(1, 2)
        ctx, space = attend(self.space, self.norm_space(tokens))
        tokens = tokens + ctx
        per_time = tokens.reshape(b, t, h * w, c).transpose(1, 2).reshape(b * h * w, t, c)
        ctx, tmaps = attend(self.time, self.norm_time(per_time))
        per_time = per_time + ctx
        per_time = per_time + self.mlp(self.norm_mlp(per_time))
        y = per_time.reshape(b, h * w, t, c).permute(0, 2, 3, 1).reshape(b, t, c, h, w)
        return (y, space, tmaps) if weights else y


def patch_rows(x, kh, kw):
    """patch.rs patch_rows: [N, C, H, W] -> ([N*Gh*Gw, C*kh*kw], (Gh, Gw)), rows in grid
    order, each ordered (channel, patch row, patch column) as a Conv2d weight is;
    pixels beyond the last whole patch dropped."""
    n, c, h, w = x.shape
    gh, gw = h // kh, w // kw
    if (gh * kh, gw * kw) != (h, w):
        x = x[:, :, :gh * kh, :gw * kw]
    rows = (x.reshape(n, c, gh, kh, gw, kw).permute(0, 2, 4, 1, 3, 5)
            .reshape(n * gh * gw, c * kh * kw))
    return rows, (gh, gw)


def patch_linear(inputs, convs):
    """patch.rs patch_linear: sum_i convs[i](inputs[i]) for unpadded convs with stride =
    kernel, as one matmul of patch rows (weights concatenated, biases summed first)."""
    n = inputs[0].shape[0]
    out, _, kh, kw = convs[0].weight.shape
    rows, g = [], (0, 0)
    for x in inputs:
        r, g = patch_rows(x, kh, kw)
        rows.append(r)
    rows = rows[0] if len(rows) == 1 else torch.cat(rows, 1)
    weights = torch.cat([cv.weight.reshape(cv.weight.shape[0], -1) for cv in convs], 1)
    y = rows.matmul(weights.t())
    biases = [cv.bias for cv in convs if cv.bias is not None]
    if biases:
        bias = biases[0]
        for b_ in biases[1:]:
            bias = bias + b_
        y = y + bias.reshape(1, out)
    gh, gw = g
    return y.reshape(n, gh * gw, out).transpose(1, 2).reshape(n, out, gh, gw)


class ChangeStem(nn.Module):
    """patch.rs ChangeStem: 1x1 conv -> GELU -> 1x1 conv -> GELU, then a patch embedding."""

    def __init__(self, in_ch, stem, dim, k):
        super().__init__()
        self.hidden = nn.Conv2d(in_ch, stem, 1)
        self.out = nn.Conv2d(stem, stem, 1)
        self.proj = nn.Conv2d(stem, dim, k, stride=k)


class PatchEmbed(nn.Module):
    """patch.rs PatchEmbed: frames (x - 0.5) * 4 embedded by `proj`; with a change
    embedding also delta = (x - x_0) * gain by `delta_proj`, |delta| (tanh |delta| when
    saturated) by `delta_magnitude_proj` and the per-pixel stem's output; all one matmul of stacked
    patch rows; + pos_space [1, 1, C, Gh, Gw] + pos_time [1, T, C, 1, 1], N(0, 0.02)."""

    def __init__(self, frames, size, patch, dim, change=None):
        """change: None or dict(magnitude=bool, gain=float, stem=int[, saturate=bool])."""
        super().__init__()
        g = (size[0] // patch[0], size[1] // patch[1])
        k = (patch[1], patch[0])

        def conv():
            return nn.Conv2d(3, dim, k, stride=k)

        self.proj = conv()
        self.delta_proj = conv() if change is not None else None
        self.delta_magnitude_proj = conv() if change is not None and change["magnitude"] else None
        self.change_stem = (ChangeStem(6 if change["magnitude"] else 3, change["stem"], dim, k)
                            if change is not None and change["stem"] > 0 else None)
        self.pos_space = nn.Parameter(torch.randn(1, 1, dim, g[1], g[0]) * 0.02)
        self.pos_time = nn.Parameter(torch.randn(1, frames, dim, 1, 1) * 0.02)
        self.change_gain = change["gain"] if change is not None else 4.0
        self.saturate = change is not None and change.get("saturate", False)

    def magnitude(self, delta):  # patch.rs PatchEmbed::magnitude
        return delta.abs().tanh() if self.saturate else delta.abs()

    def forward(self, x):  # [B, T, 3, H, W] in [0, 1] -> [B, T, C, Gh, Gw]
        b, t, c, h, w = x.shape
        scaled = (x - 0.5) * 4.0
        inputs, convs = [scaled.reshape(b * t, c, h, w)], [self.proj]
        stem_out = None
        if self.delta_proj is not None:
            first = x.narrow(1, 0, 1)
            delta = ((x - first) * self.change_gain).reshape(b * t, c, h, w)
            if self.change_stem is not None:
                st = self.change_stem
                inp = (torch.cat([delta, self.magnitude(delta)], 1)
                       if self.delta_magnitude_proj is not None else delta)
                pixels = F.gelu(st.out(F.gelu(st.hidden(inp))))
                stem_out = patch_linear([pixels], [st.proj])
            if self.delta_magnitude_proj is not None:
                inputs.append(self.magnitude(delta))
                convs.append(self.delta_magnitude_proj)
            inputs.append(delta)
            convs.append(self.delta_proj)
        y = patch_linear(inputs, convs)
        if stem_out is not None:
            y = y + stem_out
        _, d, gh, gw = y.shape
        return y.reshape(b, t, d, gh, gw) + self.pos_space + self.pos_time


class PatchMerge(nn.Module):
    """patch.rs PatchMerge: zero padding at the bottom / right to even sizes, then the
    2x2 stride-2 conv's patches as one matmul (= a 2x2 conv with that padding)."""

    def __init__(self, in_dim, out_dim):
        super().__init__()
        self.conv = nn.Conv2d(in_dim, out_dim, 2, stride=2)

    def forward(self, x):
        b, t, c, h, w = x.shape
        x = x.reshape(b * t, c, h, w)
        if h % 2 or w % 2:
            x = F.pad(x, (0, w % 2, 0, h % 2))  # left, right, top, bottom
        y = patch_linear([x], [self.conv])
        _, d, nh, nw = y.shape
        return y.reshape(b, t, d, nh, nw)


class FeatureRectification(nn.Module):
    """frm.rs: temporal gates from GAP/GMP per frame (4T -> max(4T, 8) -> 2T, ReLU,
    sigmoid) and spatial maps (1x1 conv 2C -> max(C/4, 4) -> 2, ReLU, sigmoid);
    each stream is rectified by the other: Out = In + L_T rec^T + L_S rec^S.
    gate_bias: both last biases start at that value (frm_gate_bias)."""

    def __init__(self, frames, channels, lambda_t, lambda_s, gate_bias=None):
        super().__init__()
        hidden_t = max(4 * frames, 8)
        hidden_s = max(channels // 4, 4)
        self.temporal_fc1 = nn.Linear(4 * frames, hidden_t)
        self.temporal_fc2 = nn.Linear(hidden_t, 2 * frames)
        self.spatial_conv1 = nn.Conv2d(2 * channels, hidden_s, 1)
        self.spatial_conv2 = nn.Conv2d(hidden_s, 2, 1)
        if gate_bias is not None:
            with torch.no_grad():
                self.temporal_fc2.bias.fill_(gate_bias)
                self.spatial_conv2.bias.fill_(gate_bias)
        self.relu = nn.ReLU()
        self.lambda_t = lambda_t
        self.lambda_s = lambda_s

    def temporal_weights(self, v, t):
        b, frames, c, h, w = v.shape
        fv, ft = v.reshape(b, frames, c * h * w), t.reshape(b, frames, c * h * w)
        desc = torch.cat([fv.mean(2), fv.amax(2), ft.mean(2), ft.amax(2)], 1)
        wts = torch.sigmoid(self.temporal_fc2(self.relu(self.temporal_fc1(desc))))
        return wts.narrow(1, 0, frames), wts.narrow(1, frames, frames)

    def spatial_weights(self, v, t):
        b, frames, c, h, w = v.shape
        both = torch.cat([v.reshape(b * frames, c, h, w), t.reshape(b * frames, c, h, w)], 1)
        maps = torch.sigmoid(self.spatial_conv2(self.relu(self.spatial_conv1(both))))
        maps = maps.reshape(b, frames, 2, h, w)
        return maps.narrow(2, 0, 1), maps.narrow(2, 1, 1)

    def gates(self, v, t):
        """frm.rs gates: (into vision, into tactile), [B, T, H, W] each."""
        b, frames, _, h, w = v.shape
        into_v = v.new_zeros(b, frames, h, w)
        into_t = into_v.clone()
        if self.lambda_t != 0.0:
            wv, wt = self.temporal_weights(v, t)
            into_v = into_v + wt.reshape(b, frames, 1, 1).expand(b, frames, h, w) * self.lambda_t
            into_t = into_t + wv.reshape(b, frames, 1, 1).expand(b, frames, h, w) * self.lambda_t
        if self.lambda_s != 0.0:
            wv, wt = self.spatial_weights(v, t)
            into_v = into_v + wt.reshape(b, frames, h, w) * self.lambda_s
            into_t = into_t + wv.reshape(b, frames, h, w) * self.lambda_s
        return into_v, into_t

    def forward(self, v, t):
        b, frames = v.shape[:2]
        v_out, t_out = v, t
        if self.lambda_t != 0.0:
            wv, wt = self.temporal_weights(v, t)
            v_out = v_out + (t * wt.reshape(b, frames, 1, 1, 1)) * self.lambda_t
            t_out = t_out + (v * wv.reshape(b, frames, 1, 1, 1)) * self.lambda_t
        if self.lambda_s != 0.0:
            wv, wt = self.spatial_weights(v, t)
            v_out = v_out + (t * wt) * self.lambda_s
            t_out = t_out + (v * wv) * self.lambda_s
        return v_out, t_out


class CrossModalFusion(nn.Module):
    """cross_modal.rs: per-frame cross-attention both ways (shared W_q/W_k/W_v/W_o
    when shared_qkv), LayerNorm per stream first; cat(a_v, a_t) -> proj_v / proj_t
    (2C -> C) added to each stream. Always the explicit path (weights returned)."""

    def __init__(self, dim, heads, shared):
        super().__init__()
        self.norm_v = nn.LayerNorm(dim, eps=1e-5)
        self.norm_t = nn.LayerNorm(dim, eps=1e-5)
        self.v_from_t = MultiHeadAttention(dim, heads)
        self.t_from_v = None if shared else MultiHeadAttention(dim, heads)
        self.proj_v = nn.Linear(2 * dim, dim)
        self.proj_t = nn.Linear(2 * dim, dim)

    def forward(self, v, t):
        b, frames, _, h, w = v.shape
        tv, tt = frame_tokens(v), frame_tokens(t)
        nv, nt = self.norm_v(tv), self.norm_t(tt)
        a_v, w_vt = self.v_from_t(nv, nt)
        a_t, w_tv = (self.t_from_v or self.v_from_t)(nt, nv)
        both = torch.cat([a_v, a_t], 2)
        tv = tv + self.proj_v(both)
        tt = tt + self.proj_t(both)
        return (from_frame_tokens(tv, b, frames, h, w), from_frame_tokens(tt, b, frames, h, w),
                w_vt, w_tv)


class BurnBatchNorm(nn.Module):
    """burn::nn::BatchNorm on [B, C] (PoolNorm::Batch): eps 1e-5, momentum 0.1;
    in training the batch's mean and BIASED variance normalise and also update the
    running statistics (torch.nn.BatchNorm1d would store the unbiased variance);
    in eval the running statistics. Names weight / bias / running_mean / running_var
    are those `vitac export` writes (Burn: gamma / beta)."""

    def __init__(self, features, eps=1e-5, momentum=0.1):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(features))
        self.bias = nn.Parameter(torch.zeros(features))
        self.register_buffer("running_mean", torch.zeros(features))
        self.register_buffer("running_var", torch.ones(features))
        self.eps, self.momentum = eps, momentum

    def forward(self, x):
        if self.training:
            mean = x.mean(0)
            var = (x - mean).pow(2).mean(0)
            with torch.no_grad():
                self.running_mean.mul_(1.0 - self.momentum).add_(mean.detach() * self.momentum)
                self.running_var.mul_(1.0 - self.momentum).add_(var.detach() * self.momentum)
        else:
            mean, var = self.running_mean, self.running_var
        return (x - mean) / torch.sqrt(var + self.eps) * self.weight + self.bias


# ----------------------------------------------------------------------------
# The model (str_cmfnet.rs, StrCmfNetConfig::init / StrCmfNet::forward).
# ----------------------------------------------------------------------------
class StrCmfNet(nn.Module):
    def __init__(self, c):
        super().__init__()
        c = normalise_config(c)
        err = validate(c)
        if err:
            raise ValueError(f"invalid str-cmfnet configuration: {err}")
        self.c = c
        g0 = grid(c)
        grids = [g0]
        for _ in range(1, 4):
            g = grids[-1]
            grids.append((merged(g[0]), merged(g[1])))
        self.grids = grids
        two = c["modality"] == "both"
        lt, ls = lambdas(c)
        fusion = fusion_blocks(c)
        self.vision_blocks = nn.ModuleList()
        self.tactile_blocks = nn.ModuleList()
        frms, cross = [], []
        block = 0
        for s in range(4):
            for _ in range(c["blocks"][s]):
                d, h = c["dims"][s], c["heads"][s]
                if has_vision(c):
                    self.vision_blocks.append(SpaceTimeBlock(d, h, c["mlp_ratio"]))
                if has_tactile(c):
                    self.tactile_blocks.append(SpaceTimeBlock(d, h, c["mlp_ratio"]))
                here = two and block in fusion
                frms.append(FeatureRectification(c["frames"], d, lt, ls, c["frm_gate_bias"])
                            if here and c["frm"] != "off" else None)
                cross.append(CrossModalFusion(d, h, c["shared_qkv"])
                             if here and c["cross_attention"] else None)
                block += 1
        # One entry per block, as the Rust Vec<Option<_>> (exported as frms.<block>):
        # an Identity (no parameters) where the block has no fusion layer.
        self.frms = nn.ModuleList([m if m is not None else nn.Identity() for m in frms])
        self.cross = nn.ModuleList([m if m is not None else nn.Identity() for m in cross])
        self.has_frm = [m is not None for m in frms]
        self.has_cross = [m is not None for m in cross]

        def merges(on):
            return nn.ModuleList([PatchMerge(c["dims"][s], c["dims"][s + 1])
                                  for s in range(3)] if on else [])

        self.vision_merges = merges(has_vision(c))
        self.tactile_merges = merges(has_tactile(c))
        streams = has_vision(c) + has_tactile(c)
        per_stage_time = c["frames"] if c["time_pooling"] == "per-frame" else 1
        read = [c["dims"][s] for s in read_stages(c)]
        pooled = sum(read) * streams * per_stage_time
        # Token norms before pooling, per read stage and stream (vision first).
        self.stage_norms = nn.ModuleList(
            [nn.LayerNorm(d, eps=1e-5) for d in read for _ in range(streams)]
            if c["pool_norm"] == "token" else [])
        self.pooled_norm = BurnBatchNorm(pooled) if c["pool_norm"] == "batch" else None
        change = (dict(magnitude=c["delta_magnitude"], gain=c["delta_gain"],
                       stem=c["change_stem"], saturate=c["delta_saturate"])
                  if c["frame_delta"] else None)
        self.vision_embed = (PatchEmbed(c["frames"], c["vision_size"], c["vision_patch"],
                                        c["dims"][0], change) if has_vision(c) else None)
        self.tactile_embed = (PatchEmbed(c["frames"], c["tactile_size"], c["tactile_patch"],
                                         c["dims"][0], change) if has_tactile(c) else None)
        feat = pooled + c["force_params"]
        self.head_hidden = nn.Linear(feat, c["head_hidden"]) if c["head_hidden"] > 0 else None
        self.head = nn.Linear(c["head_hidden"] if c["head_hidden"] > 0 else feat, c["classes"])
        self.dropout = nn.Dropout(c["dropout"])

    def forward(self, vision=None, tactile=None, force=None, keep_attention=False):
        """vision / tactile [B, T, 3, H, W] in [0, 1], force [B, P] standardised
        -> logits [B, classes] (and, keep_attention, the fusion weight maps)."""
        c = self.c
        v = self.vision_embed(vision) if self.vision_embed is not None and vision is not None \
            else None
        t = self.tactile_embed(tactile) if self.tactile_embed is not None and tactile is not None \
            else None
        pooled, attention = [], []
        read = read_stages(c)
        block = 0
        for s in range(4):
            for _ in range(c["blocks"][s]):
                if self.has_frm[block] and v is not None and t is not None:
                    v, t = self.frms[block](v, t)
                if v is not None:
                    v = self.vision_blocks[block](v)
                if t is not None:
                    t = self.tactile_blocks[block](t)
                if self.has_cross[block] and v is not None and t is not None:
                    v, t, w_vt, w_tv = self.cross[block](v, t)
                    if keep_attention:
                        attention += [w_vt, w_tv]
                block += 1
            if s in read:
                for stream in (v, t):
                    if stream is None:
                        continue
                    b, frames, d, h, w = stream.shape
                    tokens = stream.reshape(b, frames, d, h * w).transpose(2, 3)
                    if len(pooled) < len(self.stage_norms):
                        tokens = self.stage_norms[len(pooled)](tokens)
                    per_frame = tokens.mean(2)  # [B, T, C]
                    pooled.append(per_frame.mean(1) if c["time_pooling"] == "mean"
                                  else per_frame.reshape(b, frames * d))
            if s < 3:
                if v is not None:
                    v = self.vision_merges[s](v)
                if t is not None:
                    t = self.tactile_merges[s](t)
        if force is None:
            force = pooled[0].new_zeros(pooled[0].shape[0], c["force_params"])
        # Dropout on the sensor features only (bench: active in training, off in eval).
        pooled = torch.cat(pooled, 1)
        if self.pooled_norm is not None:
            pooled = self.pooled_norm(pooled)
        features = torch.cat([self.dropout(pooled), force], 1)
        if self.head_hidden is not None:
            features = F.gelu(self.head_hidden(features))
        logits = self.head(features)
        return (logits, attention) if keep_attention else logits


def model_from_export(path):
    """A `vitac export` file -> (config, model with its weights, strict load)."""
    c, model, _ = load_export(path, "str-cmfnet", normalise_config, StrCmfNet,
                              default="str-cmfnet")
    return c, model


def run_probe(model, path):
    """Runs a `vitac export --probe` file's inputs through `model` (eval, no grad);
    -> {head: (max |logit difference|, max |probe logit|, shape)}."""
    tensors, _ = read_safetensors(path)
    inputs = {k: v for k, v in tensors.items() if not k.startswith("logits.")}
    unknown = [k for k in inputs if k not in ("vision", "tactile", "force")]
    if unknown:
        raise ValueError(f"{path}: inputs {unknown} are not STR-CMFNet's")
    model.eval()
    with torch.no_grad():
        logits = model(inputs.get("vision"), inputs.get("tactile"), inputs.get("force"))
    heads = {k[len("logits."):]: v for k, v in tensors.items() if k.startswith("logits.")}
    if list(heads) != ["grasp_state"]:
        raise ValueError(f"{path}: heads {list(heads)}, expected grasp_state")
    ref = heads["grasp_state"]
    assert tuple(logits.shape) == tuple(ref.shape), (logits.shape, ref.shape)
    return {"grasp_state": ((logits - ref).abs().max().item(), ref.abs().max().item(),
                            tuple(ref.shape))}


# ----------------------------------------------------------------------------
# Reporting
# ----------------------------------------------------------------------------
def count_params(m):
    """Burn's num_params: every parameter, and BatchNorm's running mean / variance
    (RunningState, which Burn counts and torch keeps as buffers)."""
    running = sum(b.numel() for mod in m.modules() if isinstance(mod, BurnBatchNorm)
                  for b in (mod.running_mean, mod.running_var))
    return sum(p.numel() for p in m.parameters()) + running


PART = {"vision_embed": "embed", "tactile_embed": "embed",
        "vision_blocks": "blocks", "tactile_blocks": "blocks",
        "vision_merges": "merge", "tactile_merges": "merge",
        "frms": "frm", "cross": "cross", "stage_norms": "pool_norm",
        "pooled_norm": "pool_norm", "head": "head", "head_hidden": "head"}


def params_by_part(m):
    parts = {}
    for name, p in m.named_parameters():
        key = PART.get(name.split(".")[0], name.split(".")[0])
        parts[key] = parts.get(key, 0) + p.numel()
    return parts


def random_inputs(c, b, gen=None):
    """bench.rs random_batch: every input U(0, 1): clips [B, T, 3, H, W], force [B, P]."""
    def clip(size):
        return torch.rand(b, c["frames"], 3, size[1], size[0], generator=gen)
    return (clip(c["vision_size"]) if has_vision(c) else None,
            clip(c["tactile_size"]) if has_tactile(c) else None,
            torch.rand(b, c["force_params"], generator=gen))


def count_flops(model, x):
    from torch.utils.flop_counter import FlopCounterMode
    global ATTENTION
    model.eval()
    fc = FlopCounterMode(display=False)
    saved, ATTENTION = ATTENTION, "explicit"  # count the attention matmuls as matmuls
    try:
        with torch.no_grad(), fc:
            model(*x)
    finally:
        ATTENTION = saved
    total = fc.get_total_flops()
    by_part = {}
    # Keys are module paths ("StrCmfNet.vision_blocks.0.space.query"); a ModuleList is
    # never called itself, so its entries sit one level deeper than plain children.
    lists = {"vision_blocks", "tactile_blocks", "vision_merges", "tactile_merges",
             "frms", "cross", "stage_norms"}
    for key, ops in fc.get_flop_counts().items():
        parts = key.split(".")
        if len(parts) < 2 or len(parts) != (3 if parts[1] in lists else 2):
            continue
        k = PART.get(parts[1], parts[1])
        by_part[k] = by_part.get(k, 0) + sum(ops.values())
    return total, by_part


def describe(c, model):
    fusion = fusion_blocks(c)
    print(f"STR-CMFNet (vitac layout), T = {c['frames']}, modality {c['modality']}, camera "
          f"{c['vision_size'][0]}x{c['vision_size'][1]} / {c['vision_patch'][0]}x"
          f"{c['vision_patch'][1]} patches, tactile {c['tactile_size'][0]}x"
          f"{c['tactile_size'][1]} / {c['tactile_patch'][0]}x{c['tactile_patch'][1]}, "
          f"force params {c['force_params']}")
    print(f"  frame_delta {c['frame_delta']} (magnitude {c['delta_magnitude']}, gain "
          f"{c['delta_gain']}, change_stem {c['change_stem']}), FRM {c['frm']} (L_T, L_S) = "
          f"{lambdas(c)}, gate bias {c['frm_gate_bias']}, cross-attention "
          f"{c['cross_attention']} (shared qkv {c['shared_qkv']}), fusion before/after blocks "
          f"{fusion}")
    print(f"  head reads stages {[s + 1 for s in read_stages(c)]}, time_pooling "
          f"{c['time_pooling']}, pool_norm {c['pool_norm']}, dropout {c['dropout']}, "
          f"head_hidden {c['head_hidden']}, head in {model.head.in_features if c['head_hidden'] == 0 else model.head_hidden.in_features}")
    block = 0
    for s in range(4):
        g = model.grids[s]
        d, h = c["dims"][s], c["heads"][s]
        fb = [b for b in range(block, block + c["blocks"][s]) if b in fusion]
        print(f"  stage {s + 1}: grid {g[0]}x{g[1]} = {g[0] * g[1]} tokens/frame x T {c['frames']}"
              f" = {g[0] * g[1] * c['frames']} tokens/stream, dim {d}, heads {h} "
              f"(head size {d // h}), blocks {c['blocks'][s]}, mlp {d}->{d * c['mlp_ratio']}, "
              f"fusion at {fb}"
              + (f", then merge -> {model.grids[s + 1][0]}x{model.grids[s + 1][1]}"
                 f" ({d}->{c['dims'][s + 1]})" if s < 3 else ""))
        block += c["blocks"][s]


def bench(c, args):
    # Inference at batch 1: eval (dropout off), no autograd; training step at batch 8:
    # fresh model, dropout active, CE + backward + AdamW (mirror_harness.bench_protocol).
    y = torch.tensor([0, 1, 2, 0, 1, 2, 0, 1])
    return bench_protocol(args, lambda: StrCmfNet(c), lambda b: random_inputs(c, b),
                          lambda f, x: f(*x).numpy(),  # host read, as bench.rs's host_logits
                          lambda m, x: F.cross_entropy(m(*x), y))


# ----------------------------------------------------------------------------
# Self-test: ports of the Rust unit tests (patch.rs, frm.rs, cross_modal.rs,
# attention.rs, str_cmfnet.rs) and checks of the mirror's own parts.
# ----------------------------------------------------------------------------
def selftest():
    global ATTENTION
    torch.manual_seed(0)
    small, paper, micro = (normalise_config(PRESETS[k]) for k in ("small", "paper", "micro"))
    # str_cmfnet.rs fusion_layers_spread_evenly_and_presets_are_valid
    assert fusion_blocks(paper) == [0, 2, 4, 6]
    assert fusion_blocks(dict(paper, fusion_layers=2)) == [0, 4]
    assert fusion_blocks(dict(paper, fusion_layers=6)) == [0, 1, 3, 4, 5, 7]
    for p in (paper, small, micro):
        assert validate(p) is None, validate(p)
    assert grid(paper) == (10, 10) and grid(small) == (5, 5)
    assert vitac_flops(paper) > 5 * vitac_flops(small)
    assert [g[0] for g in StrCmfNet(paper).grids] == [10, 5, 3, 2]
    # The presets' parameter counts are the Rust model's (`vitac export` of runs).
    for name, n in PROJECT_PARAMS.items():
        got = count_params(StrCmfNet(PRESETS[name]))
        assert got == n, f"{name}: {got:,} parameters, vitac has {n:,}"
    # str_cmfnet.rs more_fusion_layers_than_blocks_are_refused
    e = validate(normalise_config(dict(small, fusion_layers=6)))
    assert "fusion_layers = 6" in e and "has 4" in e, e
    deeper = normalise_config(dict(small, fusion_layers=6, blocks=(2, 2, 1, 1)))
    assert validate(deeper) is None and len(fusion_blocks(deeper)) == 6
    m = StrCmfNet(deeper)
    assert sum(m.has_frm) == 6 and sum(m.has_cross) == 6
    try:
        StrCmfNet(dict(small, fusion_layers=6))
        raise AssertionError("6 fusion layers on 4 blocks were accepted")
    except ValueError:
        pass
    with torch.no_grad():
        # patch.rs frame_delta_adds_only_the_change
        change = dict(magnitude=False, gain=4.0, stem=0)
        pe = PatchEmbed(3, (8, 6), (4, 3), 5, change)
        without = PatchEmbed(3, (8, 6), (4, 3), 5, None)
        without.load_state_dict({k: v for k, v in pe.state_dict().items()
                                 if not k.startswith("delta_proj")})
        bias = pe.delta_proj.bias.reshape(1, 1, 5, 1, 1)
        frame = torch.rand(2, 1, 3, 6, 8)
        still = frame.repeat(1, 3, 1, 1, 1)
        assert _close(pe(still) - without(still), bias.expand(2, 3, 5, 2, 2)) < 1e-5
        moved = torch.cat([still[:, :2], frame + 0.2], 1)
        off = (pe(moved) - without(moved) - bias).abs()
        assert off[:, :2].max() < 1e-5 and off[:, 2].sum() > 1e-2
        # patch.rs change_stem_responds_only_where_pixels_changed
        torch.manual_seed(0)
        pe = PatchEmbed(3, (8, 6), (4, 3), 5, dict(magnitude=True, gain=4.0, stem=4))
        no_stem = PatchEmbed(3, (8, 6), (4, 3), 5, dict(magnitude=True, gain=4.0, stem=0))
        no_stem.load_state_dict({k: v for k, v in pe.state_dict().items()
                                 if not k.startswith("change_stem")})
        frame = torch.rand(1, 1, 3, 6, 8)
        still = frame.repeat(1, 3, 1, 1, 1)
        d = pe(still) - no_stem(still)  # [1, 3, 5, 2, 2]
        assert _close(d, d[:, :1, :, :1, :1].expand_as(d)) < 1e-5
        moved = still.clone()
        moved[0, 2, 0, 0, 0] = 1.0 - moved[0, 2, 0, 0, 0]
        e = pe(moved) - no_stem(moved)
        diff = (d - e).abs()
        assert diff[:, :2].max() < 1e-5
        assert diff[:, 2].reshape(5, 4)[:, 1:].max() < 1e-5
        assert diff[0, 2, :, 0, 0].sum() > 1e-4
        # patch.rs patch_embedding_matmul_equals_its_convolutions (values and gradients)
    m = PatchEmbed(3, (10, 7), (4, 3), 5, dict(magnitude=True, gain=4.0, stem=0))
    x = torch.rand(2, 3, 3, 7, 10, requires_grad=True)
    fused = m(x)
    b, t, c, h, w = x.shape
    scaled = ((x - 0.5) * 4.0).reshape(b * t, c, h, w)
    delta = ((x - x.narrow(1, 0, 1)) * 4.0).reshape(b * t, c, h, w)
    conv = (m.proj(scaled) + m.delta_magnitude_proj(delta.abs()) + m.delta_proj(delta))
    conv = conv.reshape(b, t, 5, 2, 2) + m.pos_space + m.pos_time
    assert tuple(fused.shape) == (2, 3, 5, 2, 2) and _close(fused, conv) < 1e-4
    wts = torch.randn(fused.shape)
    params = [m.proj.weight, m.delta_proj.weight, m.delta_magnitude_proj.weight,
              m.proj.bias, m.delta_proj.bias, m.delta_magnitude_proj.bias, x]
    gf = torch.autograd.grad((fused * wts).sum(), params)
    gc = torch.autograd.grad((conv * wts).sum(), params)
    for a, bb in zip(gf, gc):
        assert _close(a, bb) < 1e-4 * max(bb.abs().max().item(), 1.0)
    # patch.rs patch_merge_matmul_equals_the_padded_convolution
    merge = PatchMerge(4, 6)
    x = torch.randn(2, 2, 4, 3, 5, requires_grad=True)
    fused = merge(x)
    assert tuple(fused.shape) == (2, 2, 6, 2, 3)
    conv = F.conv2d(F.pad(x.reshape(4, 4, 3, 5), (0, 1, 0, 1)), merge.conv.weight,
                    merge.conv.bias, stride=2).reshape(2, 2, 6, 2, 3)
    assert _close(fused, conv) < 1e-5
    assert _close(torch.autograd.grad(fused.sum(), x)[0],
                  torch.autograd.grad(conv.sum(), x)[0]) < 1e-5
    with torch.no_grad():
        # frm.rs zero_weights_give_half_gates
        frm = FeatureRectification(3, 4, 0.5, 0.5)
        frm.temporal_fc2.weight.zero_(); frm.temporal_fc2.bias.zero_()
        frm.spatial_conv2.weight.zero_(); frm.spatial_conv2.bias.zero_()
        v, t = torch.randn(2, 3, 4, 2, 3), torch.randn(2, 3, 4, 2, 3)
        wv, wt = frm.temporal_weights(v, t)
        assert abs(wv.mean().item() - 0.5) < 1e-6 and abs(wt.max().item() - 0.5) < 1e-6
        ov, ot = frm(v, t)
        assert _close(ov, v + 0.5 * t) < 1e-5 and _close(ot, t + 0.5 * v) < 1e-5
        gv, gt = frm.gates(v, t)
        assert tuple(gv.shape) == (2, 3, 2, 3)
        for g in (gv, gt):
            assert abs(g.min().item() - 0.5) < 1e-6 and abs(g.max().item() - 0.5) < 1e-6
        # frm.rs each_stream_is_rectified_by_the_other_modality
        frm = FeatureRectification(2, 4, 1.0, 0.0)
        frm.temporal_fc2.weight.zero_()
        frm.temporal_fc2.bias.copy_(torch.tensor([30.0, 30.0, -30.0, -30.0]))
        v, t = torch.randn(1, 2, 4, 2, 2), torch.randn(1, 2, 4, 2, 2)
        ov, ot = frm(v, t)
        assert _close(ov, v) < 1e-5 and _close(ot, t + v) < 1e-5
        # frm.rs descriptor_uses_gap_and_gmp_per_frame (torch weights are [out, in])
        frames = 2
        frm = FeatureRectification(frames, 1, 1.0, 0.0)
        dd, hh = 4 * frames, frm.temporal_fc1.out_features
        frm.temporal_fc1.weight.zero_(); frm.temporal_fc1.bias.zero_()
        for k in range(min(dd, hh)):
            frm.temporal_fc1.weight[k, k] = 1.0
        frm.temporal_fc2.weight.zero_(); frm.temporal_fc2.bias.zero_()
        frm.temporal_fc2.weight[0, 0] = 1.0  # W_vision f0 <- GAP_v f0
        frm.temporal_fc2.weight[2, 3 * frames] = 1.0  # W_tactile f0 <- GMP_t f0
        v = torch.tensor([1.0, 3.0, 0.0, 0.0]).reshape(1, frames, 1, 1, 2)
        t = torch.tensor([0.5, 4.0, 0.0, 0.0]).reshape(1, frames, 1, 1, 2)
        wv, wt = frm.temporal_weights(v, t)
        assert abs(wv[0, 0].item() - torch.sigmoid(torch.tensor(2.0)).item()) < 1e-5
        assert abs(wt[0, 0].item() - torch.sigmoid(torch.tensor(4.0)).item()) < 1e-5
        # frm.rs a_negative_gate_bias_starts_the_module_near_the_identity
        v, t = torch.randn(2, 4, 8, 3, 3), torch.randn(2, 4, 8, 3, 3)
        frm = FeatureRectification(4, 8, 0.5, 0.5, -4.0)
        wv, wt = frm.temporal_weights(v, t)
        sv, st = frm.spatial_weights(v, t)
        assert max(wv.mean().item(), wt.mean().item(), sv.mean().item(), st.mean().item()) < 0.08
        assert FeatureRectification(4, 8, 0.5, 0.5).temporal_weights(v, t)[0].mean() > 0.2
        # cross_modal.rs a_single_key_gets_all_the_attention
        ca = CrossModalFusion(8, 2, True)
        v, t = torch.randn(2, 3, 8, 1, 1), torch.randn(2, 3, 8, 1, 1)
        fv, _, w_vt, _ = ca(v, t)
        assert tuple(w_vt.shape) == (6, 2, 1, 1) and (w_vt - 1).abs().max() < 1e-6
        nt, nv = ca.norm_t(frame_tokens(t)), ca.norm_v(frame_tokens(v))
        a_v = ca.v_from_t.output(ca.v_from_t.value(nt))
        a_t = ca.v_from_t.output(ca.v_from_t.value(nv))
        expect = frame_tokens(v) + ca.proj_v(torch.cat([a_v, a_t], 2))
        assert _close(frame_tokens(fv), expect) < 1e-5
        # cross_modal.rs attention_rows_sum_to_one
        ca = CrossModalFusion(8, 4, False)
        _, _, _, w_tv = ca(torch.randn(1, 2, 8, 3, 3), torch.randn(1, 2, 8, 3, 3))
        assert tuple(w_tv.shape) == (2, 4, 9, 9) and (w_tv.sum(3) - 1).abs().max() < 1e-5
        # attention.rs fused_context_equals_the_explicit_path
        attn = MultiHeadAttention(16, 4)
        for lq, lk in [(5, 5), (7, 3), (40, 600)]:
            q, kv = torch.randn(3, lq, 16), torch.randn(3, lk, 16)
            assert _close(attn.forward_context(q, kv), attn(q, kv)[0]) < 1e-5
    attn = MultiHeadAttention(8, 2)
    x = torch.randn(2, 6, 8, requires_grad=True)
    a, bb = attn.forward_context(x, x), attn(x, x)[0]
    assert _close(a, bb) < 1e-6
    assert _close(torch.autograd.grad(a.sum(), x)[0], torch.autograd.grad(bb.sum(), x)[0]) < 1e-6
    with torch.no_grad():
        # str_cmfnet.rs every_ablation_gives_logits_of_the_right_shape (micro, blocks 2x4)
        for frm_mode in ["full", "time-only", "space-only", "off"]:
            for ca_on in [True, False]:
                for fl in [2, 4, 6]:
                    for mod in ["both", "vision", "tactile"]:
                        c = normalise_config(dict(micro, frm=frm_mode, cross_attention=ca_on,
                                                  fusion_layers=fl, modality=mod,
                                                  blocks=(2, 2, 2, 2)))
                        m = StrCmfNet(c).eval()
                        logits, att = m(*random_inputs(c, 2), keep_attention=True)
                        assert tuple(logits.shape) == (2, 3)
                        assert len(att) == (2 * len(fusion_blocks(c))
                                            if mod == "both" and ca_on else 0)
                        assert sum(m.has_frm) == (fl if mod == "both" and frm_mode != "off"
                                                  else 0)
        # str_cmfnet.rs head_width_follows_the_stages_it_reads
        as_written = normalise_config(dict(micro, frame_delta=False, delta_magnitude=False,
                                           time_pooling="mean", head_stages=1))
        assert StrCmfNet(as_written).head.in_features == 2 * 24 + 1
        assert StrCmfNet(micro).head.in_features == 2 * (16 + 16 + 24 + 24) * 4 + 1
        assert not paper["frame_delta"] and paper["head_stages"] == 1
        for pool_norm in ["token", "batch", "none"]:
            c = dict(as_written, pool_norm=pool_norm)
            assert tuple(StrCmfNet(c).eval()(*random_inputs(c, 3)).shape) == (3, 3)
        # The explained path (weights kept, explicit) and the three attention modes
        # compute the same logits (space_time.rs forward_with_weights; the Rust
        # the_explained_forward_gives_the_same_logits test).
        for mod in ["both", "tactile"]:
            c = dict(micro, modality=mod)
            m = StrCmfNet(c).eval()
            x = random_inputs(c, 1)
            outs = []
            for mode in ["mirror", "explicit", "sdpa"]:
                ATTENTION = mode
                outs.append(m(*x))
            ATTENTION = "mirror"
            assert max(_close(outs[0], o) for o in outs[1:]) < 1e-4
            blk = m.tactile_blocks[0]
            y0 = m.tactile_embed(x[1])
            y, sp, tm = blk(y0, weights=True)
            assert _close(y, blk(y0)) < 1e-5
            assert tuple(sp.shape) == (c["frames"], 2, 25, 25) and tuple(tm.shape) == (25, 2, 4, 4)
    # Every switch builds and runs, in train mode too (dropout, BatchNorm statistics).
    variants = [dict(pool_norm="batch", head_hidden=16, change_stem=4, frm_gate_bias=-4.0,
                     delta_gain=2.0),
                dict(modality="vision", time_pooling="mean", head_stages=2),
                dict(modality="tactile", pool_norm="none"),
                dict(shared_qkv=False, frm="time-only", fusion_layers=2, blocks=(2, 2, 1, 1),
                     force_params=2),
                dict(frm="space-only", cross_attention=False, delta_magnitude=False,
                     change_stem=3),
                dict(frm="off", frame_delta=False, fusion_layers=6, blocks=(2, 2, 1, 1),
                     vision_size=(56, 30), vision_patch=(8, 5), tactile_size=(56, 36),
                     tactile_patch=(8, 6), dropout=0.3)]
    # Burn's num_params of these variants (`vitac export` of micro runs with these
    # --set switches; BatchNorm's running statistics included, as Burn counts them).
    rust_params = [103_159, 33_926, 34_646, 90_677, 72_186, 92_390]
    for i, (kw, n) in enumerate(zip(variants, rust_params)):
        c = normalise_config(dict(micro, **kw))
        m = StrCmfNet(c).train()
        assert count_params(m) == n, f"variant {i}: {count_params(m):,} parameters, vitac {n:,}"
        x = random_inputs(c, 4)
        loss = F.cross_entropy(m(*x), torch.tensor([0, 1, 2, 0]))
        loss.backward()
        # Every parameter gets a gradient, but the FRM branch a mode switches off: the
        # Rust FRM builds both branches whatever lambda_t / lambda_s (time-only keeps
        # spatial convs that never run, space-only a temporal MLP).
        unused = {k for k, p in m.named_parameters() if p.grad is None}
        off = {"time-only": "spatial_", "space-only": "temporal_"}.get(c["frm"])
        assert all(off and k.startswith("frms.") and f".{off}" in k for k in unused), \
            f"variant {i}: unused parameters {sorted(unused)}"
        if m.pooled_norm is not None:
            assert m.pooled_norm.running_var.ne(1.0).any()
    # The Burn BatchNorm port: biased variance, momentum 0.1; running stats in eval.
    bn = BurnBatchNorm(3).train()
    x = torch.randn(5, 3)
    y = bn(x)
    assert _close(y, (x - x.mean(0)) / torch.sqrt(x.var(0, unbiased=False) + 1e-5)) < 1e-5
    assert _close(bn.running_var, 0.9 + 0.1 * x.var(0, unbiased=False)) < 1e-6
    # safetensors round trip, strict names: a model's state_dict written and read back.
    import tempfile
    c = dict(micro, pool_norm="batch", change_stem=2, head_hidden=8, fusion_layers=2,
             blocks=(2, 1, 1, 1))
    m = StrCmfNet(c).eval()
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "m.safetensors")
        cfg = {"model": "str-cmfnet", **{k: (list(v) if isinstance(v, tuple) else v)
                                         for k, v in normalise_config(c).items()}}
        write_safetensors(path, m.state_dict(),
                          {"vitac.model": "str-cmfnet", "vitac.config": json.dumps(cfg)})
        c2, m2 = model_from_export(path)
        assert c2 == normalise_config(c)
        x = random_inputs(c, 2)
        with torch.no_grad():
            assert _close(m(*x), m2.eval()(*x)) == 0.0
        # The Rust Vec<Option<_>> names: frms / cross entries only at fusion blocks.
        names = set(m.state_dict())
        assert any(n.startswith("frms.0.") for n in names)
        assert not any(n.startswith("frms.1.") for n in names)
        assert any(n.startswith(f"frms.{fusion_blocks(c)[1]}.") for n in names)
    print("selftest ok: ports of the patch / frm / cross_modal / attention / str_cmfnet unit "
          "tests, parameter counts of small and paper, every switch, safetensors round trip")


def _attention_args(ap):
    ap.add_argument("--attention", choices=["mirror", "explicit", "sdpa"], default="mirror",
                    help="mirror: fused in the space-time blocks at inference, as vitac")
    ap.add_argument("--sdpa", action="store_true", help="= --attention sdpa (not the mirror)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_args(ap, sorted(PRESETS), "small",
             threads_help="torch intra-op threads (vitac bench: rayon threads = cores)",
             compile_mode_help="torch.compile mode (default / reduce-overhead / "
             "max-autotune)", after={"--compile-mode": _attention_args})
    args = ap.parse_args()
    set_threads(args)
    if args.selftest:
        selftest()
        return
    check_weights_args(ap, args)

    global ATTENTION
    ATTENTION = "sdpa" if args.sdpa else args.attention
    torch.manual_seed(0)
    if args.weights:
        c, model = model_from_export(args.weights)
        label = os.path.basename(args.weights)
        file_values = sum(t.numel() for t in read_safetensors(args.weights)[0].values())
    else:
        c = apply_sets(PRESETS[args.preset], args.set)
        model = StrCmfNet(c)
        label = args.preset
        file_values = None
    params = count_params(model)
    out = {"preset": label, "params": params}
    log = quiet_log(args)

    if not args.json_only:
        describe(c, model)
    pp = params_by_part(model)
    log("parameters by part: " + ", ".join(f"{k} {v:,}" for k, v in pp.items()))
    proj = PROJECT_PARAMS.get(label) if not args.set else None
    trainable = sum(p.numel() for p in model.parameters())
    rc = log_params(log, params, proj, label, file_values, trainable)

    if args.probe:
        res = run_probe(model, args.probe)
        for head, (diff, mag, shape) in res.items():
            log(probe_line(args.probe, head, diff, mag, shape, args.tol))
            out["probe_max_abs_diff"] = diff
            out["probe_max_abs_logit"] = mag
            if diff > args.tol:
                rc = 1

    # Shapes / check: one forward at batch 2, attention maps as the Rust outputs.
    with torch.no_grad():
        logits, att = model.eval()(*random_inputs(c, 2), keep_attention=True)
    assert logits.shape == (2, c["classes"]), logits.shape
    log(f"forward ok: logits {tuple(logits.shape)}, {len(att)} cross-attention maps "
        + (f"{tuple(att[0].shape)} ... {tuple(att[-1].shape)}"
           if att and att[0] is not None else "(none, or not materialised with sdpa)"))

    formula, fparts = vitac_flops(c, parts=True)
    out["gflops_vitac_formula"] = round(formula / 1e9, 4)
    if not args.no_flops:
        total, cparts = count_flops(model, random_inputs(c, 1))
        out["gflops"] = round(total / 1e9, 4)
        log(f"GFLOPs / forward, batch 1: counted {total / 1e9:.4f}, vitac formula "
            f"{formula / 1e9:.4f}")
        for k in ["embed", "blocks", "frm", "cross", "merge", "head"]:
            a, b = cparts.get(k, 0), fparts.get(k, 0)
            log(f"    {k:7s} counted {a / 1e6:10.3f} MFLOP   formula {b / 1e6:10.3f} MFLOP"
                f"   diff {(a - b) / 1e6:+.4f}")
    else:
        out["gflops"] = None

    if args.bench:
        check_busy(out)
        r = bench(c, args)
        out.update(r)
        log_bench(log, r, f" [attention {ATTENTION}]")
    finish(out, rc, ATTENTION)


if __name__ == "__main__":
    main()
