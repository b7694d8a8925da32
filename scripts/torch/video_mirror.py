"""What timesformer_torch.py and vivit_torch.py share: the clip samples they read
(STR-CMFNet's grasp-state clips, GVT's slip windows), masked attention, the export /
probe check, the `vitac bench` timing protocol and the command line.

Not run on its own. The blocks both models reuse from STR-CMFNet's mirror
(MultiHeadAttention, Mlp, SpaceTimeBlock, patch_linear: ports of nn/attention.rs,
nn/mlp.rs, nn/space_time.rs, nn/patch.rs) are imported from strcmfnet_torch.py, and so
is its attention switch (strcmfnet_torch.ATTENTION: mirror / explicit / sdpa).
"""
import argparse
import copy
import json
import math
import os
import sys
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from mirror_harness import (  # noqa: E402
    SET_HELP_DOTTED, add_args, bench_protocol, check_busy, check_weights_args, finish,
    load_export, log_bench, log_params, parse_set, probe_line, quiet_log, report_flops,
    set_threads)
import strcmfnet_torch as sc  # noqa: E402
from strcmfnet_torch import (  # noqa: E402,F401
    MultiHeadAttention, Mlp, SpaceTimeBlock, patch_linear, explicit_attention,
    read_safetensors, write_safetensors, _close,
)

# ----------------------------------------------------------------------------
# Samples: StrCmfNetConfig (grasp-state clips) and GvtConfig (slip windows).
# Only the task fields are read; a config's network fields are carried untouched.
# ----------------------------------------------------------------------------
# StrCmfNetConfig::{small, paper, micro} as strcmfnet_torch.py ports them.
GRASP = {k: dict(v) for k, v in sc.PRESETS.items()}


def gvt_d1():
    """GvtConfig::d1 (gvt.rs)."""
    return dict(tactile_format="taxels", vision_frames=5, tactile_steps=11,
                vision_size=(64, 48), tactile_size=(64, 48), window_s=0.4, stride_s=0.05,
                reach_back=True, cnn_channels=16, taxel_hidden=0, taxel_change=False,
                conv_channels=(64, 32), conv_kernel=1, conv_padding=0, specific_layers=5,
                cross_layers=5, fusion_layers=5, heads=8, fusion_heads=8, fc_hidden=64,
                dropout=0.1, modality="both", modal_specific=True, cross_modal=True,
                slip_weight=10.0, lr=1e-6, batch_size=512, tactile_width=0,
                cache_frozen_features=True)


def gvt_d0():
    """GvtConfig::d0: 8 aligned camera and GelSight frames of 80 x 60."""
    return dict(gvt_d1(), tactile_format="images", vision_frames=8, tactile_steps=8,
                vision_size=(80, 60), tactile_size=(80, 60), window_s=0.8, stride_s=0.1,
                conv_channels=(64, 64), conv_kernel=2, specific_layers=3, cross_layers=3,
                fusion_layers=5, heads=4, fusion_heads=4, lr=5e-5, batch_size=64,
                slip_weight=3.0)


MODALITIES = ("both", "vision", "tactile")


def tup(v):
    return tuple(int(x) for x in v)


def grasp_inputs(s):
    """The task side of a StrCmfNetConfig dict: sizes as tuples, modality checked."""
    s = dict(s)
    for k in ("vision_size", "vision_patch", "tactile_size", "tactile_patch"):
        s[k] = tup(s[k])
    if s["modality"] not in MODALITIES:
        raise ValueError(f"config: modality = {s['modality']!r}, expected one of {MODALITIES}")
    return s


def clip_shapes(s):
    """str_cmfnet.rs clip_shapes: (input name, (w, h), (pw, ph)) of each present stream."""
    out = []
    if s["modality"] != "tactile":
        out.append(("vision", s["vision_size"], s["vision_patch"]))
    if s["modality"] != "vision":
        out.append(("tactile", s["tactile_size"], s["tactile_patch"]))
    return out


def patch_fit_error(shapes):
    """The patch check both validate()s make."""
    for name, (w, h), (pw, ph) in shapes:
        if pw == 0 or ph == 0 or w < pw or h < ph:
            return f"{name}: patches {pw}x{ph} do not fit frames {w}x{h}"
    return None


def config_json(c):
    """A config dict as `vitac.config` holds it (tuples as lists)."""
    def conv(v):
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v
    return conv(c)


def apply_sets(c, sets, normalise):
    """`--set KEY=VALUE` (value JSON, else a string; dotted keys reach nested fields, as
    `vitac train --set`), applied in order; a key the config lacks is an error."""
    c = copy.deepcopy(c)
    for s in sets:
        k, v = parse_set(s)
        path = k.split(".")
        node = c
        for p in path[:-1]:
            if not isinstance(node.get(p), dict):
                raise ValueError(f"--set {k}: {p} is not a config section")
            node = node[p]
        if path[-1] not in node:
            raise ValueError(f"--set {k}: not a field of the config")
        node[path[-1]] = v
    return normalise(c)


# ----------------------------------------------------------------------------
# Masked attention (attention.rs forward_masked, no causal band): explicit
# softmax(Q K^T / sqrt(d) + (mask - 1) * 1e9) V.
# ----------------------------------------------------------------------------
def key_penalty(mask, groups, length):
    """[G, L] (1 real, 0 padding) -> [G, 1, 1, L]: 0 where real, -1e9 where padded."""
    return ((mask - 1.0) * 1e9).reshape(groups, 1, 1, length)


def attend_masked(q, k, v, key_mask=None):
    """q, k, v [G, h, L, dh]; key_mask [G, Lk] or None -> (context, weights or None).
    Explicit, as the Rust paths that take a mask always are; --attention sdpa runs the
    fused kernel with the same additive mask (not the mirror)."""
    g, lk = q.shape[0], k.shape[2]
    pen = key_penalty(key_mask, g, lk) if key_mask is not None else None
    if sc.ATTENTION == "sdpa":
        return F.scaled_dot_product_attention(q, k, v, attn_mask=pen), None
    scores = q.matmul(k.transpose(2, 3)) / math.sqrt(q.shape[-1])
    if pen is not None:
        scores = scores + pen
    weights = torch.softmax(scores, dim=3)
    return weights.matmul(v), weights


def mha_masked(mha, q, kv, key_mask=None):
    """MultiHeadAttention::forward_masked(q, kv, key_mask, false) -> (context, weights)."""
    n, lq, c = q.shape
    query, key, value = mha.project_heads(q, kv)
    ctx, weights = attend_masked(query, key, value, key_mask)
    return mha.output(ctx.transpose(1, 2).reshape(n, lq, c)), weights


# ----------------------------------------------------------------------------
# Export / probe
# ----------------------------------------------------------------------------
def count_params(m):
    """Burn's num_params (no running statistics in these models)."""
    return sum(p.numel() for p in m.parameters())


def model_from_export(spec, path):
    c, model, tensors = load_export(path, spec.name, spec.normalise, spec.build)
    return c, model, sum(t.numel() for t in tensors.values())


def run_probe(spec, c, model, path):
    """A `vitac export --probe` file's inputs (and `<name>.mask`s) through the model in
    eval mode -> {head: (max |logit difference|, max |probe logit|, shape)}."""
    tensors, meta = read_safetensors(path)
    if meta.get("vitac.model", spec.name) != spec.name:
        raise ValueError(f"{path}: a probe of {meta.get('vitac.model')!r}")
    inputs = {k: v for k, v in tensors.items() if not k.startswith("logits.")}
    known = spec.input_names(c)
    unknown = [k for k in inputs if k not in known]
    if unknown:
        raise ValueError(f"{path}: inputs {unknown} are not {spec.name}'s ({known})")
    heads = {k[len("logits."):]: v for k, v in tensors.items() if k.startswith("logits.")}
    head = spec.head(c)[0]
    if list(heads) != [head]:
        raise ValueError(f"{path}: heads {list(heads)}, expected {head}")
    model.eval()
    with torch.no_grad():
        logits = model(inputs)
    ref = heads[head]
    assert tuple(logits.shape) == tuple(ref.shape), (logits.shape, ref.shape)
    return {head: ((logits - ref).abs().max().item(), ref.abs().max().item(),
                   tuple(ref.shape))}


def masks_of(inputs):
    return {k: v for k, v in inputs.items() if k.endswith(".mask")}


# ----------------------------------------------------------------------------
# FLOPs and timing (bench.rs protocol, as strcmfnet_torch.py's bench)
# ----------------------------------------------------------------------------
def count_flops(model, x):
    from torch.utils.flop_counter import FlopCounterMode
    model.eval()
    fc = FlopCounterMode(display=False)
    saved, sc.ATTENTION = sc.ATTENTION, "explicit"  # attention matmuls counted as matmuls
    try:
        with torch.no_grad(), fc:
            model(x)
    finally:
        sc.ATTENTION = saved
    return fc.get_total_flops()


def bench(spec, c, args):
    """Batch 1 in eval / inference mode (p50, p99 = sorted[round((n - 1) q)]), then a
    fresh model's training step at batch 8 (labels i % classes, cross-entropy, AdamW
    lr 1e-4, betas (0.9, 0.999), eps 1e-5, weight decay 0.01), first step discarded,
    median = sorted[n / 2]. Inputs U(0, 1), masks all real (bench.rs random_batch)."""
    classes = spec.head(c)[1]
    y = torch.tensor([i % classes for i in range(8)])
    return bench_protocol(args, lambda: spec.build(c), lambda b: spec.random_inputs(c, b),
                          lambda f, x: f(x).numpy(),  # host read, as bench.rs's host_logits
                          lambda m, x: F.cross_entropy(m(x), y))


def roundtrip_check(spec, c):
    """A model's state_dict written as an export (config metadata) and read back strict."""
    import tempfile
    m = spec.build(c).eval()
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "m.safetensors")
        write_safetensors(path, m.state_dict(),
                          {"vitac.model": spec.name,
                           "vitac.config": json.dumps({"model": spec.name, **config_json(c)})})
        c2, m2, values = model_from_export(spec, path)
        assert config_json(c2) == config_json(spec.normalise(c)) and values == count_params(m)
        x = spec.random_inputs(c, 2)
        with torch.no_grad():
            assert _close(m(x), m2.eval()(x)) == 0.0
    return set(m.state_dict())


def train_step_check(spec, c, unused_ok=lambda name: False):
    """Train mode, one backward: every parameter gets a gradient (but those unused_ok
    names, which the Rust forward leaves out of the logits too)."""
    m = spec.build(c).train()
    x = spec.random_inputs(c, 3)
    classes = spec.head(c)[1]
    F.cross_entropy(m(x), torch.tensor([i % classes for i in range(3)])).backward()
    unused = sorted(k for k, p in m.named_parameters() if p.grad is None and not unused_ok(k))
    assert not unused, f"parameters without a gradient: {unused}"


# ----------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------
def main(spec, doc):
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    add_args(ap, list(spec.presets), list(spec.presets)[0], set_help=SET_HELP_DOTTED,
             threads_help="torch intra-op threads",
             after={"--compile-mode": lambda ap: ap.add_argument(
                 "--attention", choices=["mirror", "explicit", "sdpa"], default="mirror",
                 help=spec.attention_help)})
    args = ap.parse_args()
    set_threads(args)
    if args.selftest:
        t0 = time.perf_counter()
        spec.selftest()
        print(f"({time.perf_counter() - t0:.1f} s)")
        return
    check_weights_args(ap, args)
    sc.ATTENTION = args.attention
    torch.manual_seed(0)
    if args.weights:
        c, model, file_values = model_from_export(spec, args.weights)
        label = os.path.basename(args.weights)
    else:
        c = apply_sets(spec.presets[args.preset], args.set, spec.normalise)
        model = spec.build(c)
        label = args.preset
        file_values = None
    params = count_params(model)
    out = {"preset": label, "params": params}
    log = quiet_log(args)
    if not args.json_only:
        spec.describe(c, model)
    proj = spec.rust_params.get(label) if not args.set else None
    rc = log_params(log, params, proj, label, file_values)
    if args.probe:
        res = run_probe(spec, c, model, args.probe)
        pm = masks_of(read_safetensors(args.probe)[0])
        for head, (diff, mag, shape) in res.items():
            masks = ", ".join(f"{k} {m.sum().item():.0f}/{m.numel()} real" for k, m in pm.items())
            log(probe_line(args.probe, head, diff, mag, shape, args.tol,
                           f"; masks {masks}" if pm else ""))
            out["probe_max_abs_diff"] = diff
            out["probe_max_abs_logit"] = mag
            if diff > args.tol:
                rc = 1
    with torch.no_grad():
        logits = model.eval()(spec.random_inputs(c, 2))
    classes = spec.head(c)[1]
    assert tuple(logits.shape) == (2, classes), logits.shape
    log(f"forward ok: logits {tuple(logits.shape)}")
    report_flops(args, log, out, spec.flops(c),
                 lambda: count_flops(model, spec.random_inputs(c, 1)))
    if args.bench:
        check_busy(out)
        r = bench(spec, c, args)
        out.update(r)
        log_bench(log, r, f" [attention {sc.ATTENTION}]", compiled=False, eager=False)
    finish(out, rc, sc.ATTENTION)
