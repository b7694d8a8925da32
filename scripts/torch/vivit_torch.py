#!/usr/bin/env python3
"""ViViT exactly as vitac builds it, in PyTorch: a mirror to check and time against.

Mirrors crates/vitac-models/src/models/vivit.rs (Burn 0.22): per stream a patch
embedding (nn/patch.rs patch_linear: the stride = kernel Conv2d `embed` as one matmul
of patch rows, on the raw [0, 1] frames), learned positions pos_space [1, 1, N, d] and
pos_time [1, T, 1, d] (cut to the clip's T), then one of ViViT's factorisations, the
mean over real frames through a LayerNorm as the stream's summary; the summaries (and
the force parameters on grasp states) through Linear(streams * dim + P, classes).

  heads    (model 4) `blocks.<i>`: pre-LN FactorisedBlock; its FactorisedAttention
           (q / k / v / out) runs heads 0 .. h/2 over each frame's tokens and h/2 .. h
           over each token position's frames (padded frames masked out as keys),
           both groups concatenated before `out`; then the MLP (mlp_ratio).
  encoder  (model 2) `spatial.<i>` over each frame's tokens, the frame's mean token,
           `temporal.<i>` over the frames (masked): GVT's SelfBlock (gvt.rs: pre-LN,
           MultiHeadAttention::forward_masked, an MLP of twice the width whatever
           mlp_ratio says, dropout 0).
Every attention here is the explicit softmax(QK^T / sqrt(d) + (mask - 1) 1e9) V path, as
in the Rust model (it never takes the fused kernel).

Samples (`samples.task`): `grasp-state` (STR-CMFNet's clips, inputs vision / tactile
[B, T, 3, H, W] and force [B, P], 3 classes, no masks) or `slip` (GVT's windows:
vision [B, <= vision_frames, 3, H, W], tactile [B, <= tactile_steps, 3, H, W], each
with a `<name>.mask` [B, T] (1 real, 0 padding) that the time heads / temporal
transformer and the frame pooling honour; patches of (w / slip_grid.0, h / slip_grid.1);
2 classes, no force).

Usage (torch only; see README.md):
  python vivit_torch.py --preset small                       # layout, params, FLOPs
  python vivit_torch.py --preset micro --set factorisation=encoder
  python vivit_torch.py --weights RUN.safetensors --probe PROBE.safetensors
  python vivit_torch.py --preset slip --bench --threads 2
  python vivit_torch.py --selftest
Options as strcmfnet_torch.py's (--set KEY=VALUE, dotted keys reach `samples.*`; --weights,
--probe, --tol, --threads, --bench, --runs, --warmup, --train-steps, --compile,
--attention mirror|explicit (both the explicit path here) | sdpa (fused with the same
masks, not the mirror), --no-flops, --json-only). The last line printed is one JSON
object {"preset", "params", "gflops", "b1_p50_ms", "b1_p99_ms", "train_b8_ms", ...};
gflops_vitac_formula is the port of VivitConfig::flops().
"""
import copy
import os
import sys

import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import strcmfnet_torch as sc  # noqa: E402
import video_mirror as vm  # noqa: E402
from video_mirror import MultiHeadAttention, Mlp, patch_linear, _close  # noqa: E402

FACTORISATIONS = ("heads", "encoder")
TASKS = ("grasp-state", "slip")


def grasp_samples(name):
    return {"task": "grasp-state", **vm.GRASP[name]}


def paper():
    """VivitConfig::paper: Han et al.'s size, 12 x 16 patches on 160 x 120 frames for
    both streams of STR-CMFNet's paper clips, D = 256, depth 8, 16 heads."""
    s = dict(grasp_samples("paper"), vision_size=(160, 120), vision_patch=(16, 12),
             tactile_size=(160, 120), tactile_patch=(16, 12))
    return dict(samples=s, slip_grid=(10, 10), factorisation="heads", dim=256, depth=8,
                heads=16, mlp_ratio=4, lr=5e-4, batch_size=8)


def small():
    """VivitConfig::small: STR-CMFNet's small clips, width 96, 4 layers, 4 heads."""
    return dict(paper(), samples=grasp_samples("small"), dim=96, depth=4, heads=4, mlp_ratio=2)


def slip():
    """VivitConfig::slip: the small width on GVT's D0 windows."""
    return dict(small(), samples={"task": "slip", **vm.gvt_d0()}, lr=5e-4, batch_size=32)


def micro():
    """VivitConfig::micro: STR-CMFNet's micro clips, width 16, 1 layer, 2 heads."""
    return dict(small(), samples=grasp_samples("micro"), dim=16, depth=1, heads=2)


PRESETS = {"small": small(), "paper": paper(), "slip": slip(), "micro": micro()}
FIELDS = ("samples", "slip_grid", "factorisation", "dim", "depth", "heads", "mlp_ratio",
          "lr", "batch_size")
# Burn's num_params of the presets (`vitac export` of 1-epoch runs).
RUST_PARAMS = {"small": 747_462, "paper": 12_989_446, "slip": 647_618, "micro": 10_182}


def normalise(c):
    c = copy.deepcopy(dict(c))
    c.pop("model", None)
    missing = [k for k in FIELDS if k not in c]
    extra = [k for k in c if k not in FIELDS]
    if missing or extra:
        raise ValueError(f"config: missing fields {missing}, unknown fields {extra}")
    s = c["samples"]
    if s.get("task") not in TASKS:
        raise ValueError(f"config: samples.task = {s.get('task')!r}, expected one of {TASKS}")
    if s["task"] == "grasp-state":
        c["samples"] = vm.grasp_inputs(s)
    else:
        s = dict(s)
        for k in ("vision_size", "tactile_size"):
            s[k] = vm.tup(s[k])
        if s["modality"] not in vm.MODALITIES:
            raise ValueError(f"config: samples.modality = {s['modality']!r}")
        c["samples"] = s
    c["slip_grid"] = vm.tup(c["slip_grid"])
    if c["factorisation"] not in FACTORISATIONS:
        raise ValueError(f"config: factorisation = {c['factorisation']!r}, expected one of "
                         f"{FACTORISATIONS}")
    return c


def is_slip(c):
    return c["samples"]["task"] == "slip"


def streams(c):
    """VivitConfig::streams: (input name, (w, h), (pw, ph)) of each present stream."""
    s = c["samples"]
    if not is_slip(c):
        return vm.clip_shapes(s)
    gx, gy = c["slip_grid"]

    def patch(size):
        return (size[0] // max(gx, 1), size[1] // max(gy, 1))

    out = []
    if s["modality"] != "tactile":
        out.append(("vision", s["vision_size"], patch(s["vision_size"])))
    if s["modality"] != "vision":
        out.append(("tactile", s["tactile_size"], patch(s["tactile_size"])))
    return out


def frames(c, name):
    """VivitConfig::frames: frames a stream's clips hold at most."""
    s = c["samples"]
    if not is_slip(c):
        return s["frames"]
    return s["vision_frames"] if name == "vision" else s["tactile_steps"]


def force_params(c):
    return 0 if is_slip(c) else c["samples"]["force_params"]


def classes(c):
    return 2 if is_slip(c) else 3


def validate(c):
    """VivitConfig::validate: None, or the Rust message."""
    split = 2 if c["factorisation"] == "heads" else 1
    if c["heads"] == 0 or c["heads"] % split or c["dim"] % c["heads"]:
        return (f"dim {c['dim']} does not split into {c['heads']} heads"
                + (" (an even number: half over space, half over time)" if split == 2 else ""))
    if c["depth"] == 0 or c["mlp_ratio"] == 0:
        return "depth and mlp_ratio must be positive"
    s = c["samples"]
    if is_slip(c) and s["tactile_format"] == "taxels" and s["modality"] != "vision":
        return ("ViViT cuts frames into patches; taxel series have none (set "
                "samples.tactile_format=images, or use early-fusion)")
    return vm.patch_fit_error(streams(c))


def vitac_flops(c):
    """Port of VivitConfig::flops() (batch 1, 2 per multiply-add)."""
    d = float(c["dim"])
    f = 0.0
    for name, (w, h), (pw, ph) in streams(c):
        t = float(frames(c, name))
        n = float((w // pw) * (h // ph))
        f += 2.0 * t * n * (3 * pw * ph) * d
        mlp = 2.0 * 2.0 * d * d * c["mlp_ratio"]
        if c["factorisation"] == "heads":
            per = t * n * (2.0 * 4.0 * d * d + 2.0 * d * (n + t) + mlp)
        else:
            mlp = 2.0 * 2.0 * d * d * 2.0
            per = (t * n * (2.0 * 4.0 * d * d + 4.0 * n * d + mlp)
                   + t * (2.0 * 4.0 * d * d + 4.0 * t * d + mlp))
        f += c["depth"] * per
    return f


class FactorisedAttention(nn.Module):
    """vivit.rs FactorisedAttention: q, k, v, out (d -> d); heads 0 .. h/2 over space,
    h/2 .. h over time."""

    def __init__(self, d, heads):
        super().__init__()
        self.q = nn.Linear(d, d)
        self.k = nn.Linear(d, d)
        self.v = nn.Linear(d, d)
        self.out = nn.Linear(d, d)
        self.heads = heads

    def forward(self, x, frames=None):
        """x [B, T, N, d], frames [B, T] (1 real, 0 padding) -> ([B, T, N, d],
        (space maps [B*T, h/2, N, N], time maps [B*N, h/2, T, T]))."""
        b, t, n, d = x.shape
        h = self.heads
        dh, half = d // h, h // 2

        def split(y):
            return y.reshape(b, t, n, h, dh)

        q, k, v = split(self.q(x)), split(self.k(x)), split(self.v(x))

        def space(y):
            return y.narrow(3, 0, half).reshape(b * t, n, half, dh).transpose(1, 2)

        def time(y):
            return (y.narrow(3, half, h - half).transpose(1, 2)  # [B, N, T, h/2, dh]
                    .reshape(b * n, t, h - half, dh).transpose(1, 2))

        s, space_maps = vm.attend_masked(space(q), space(k), space(v), None)
        s = s.transpose(1, 2).reshape(b, t, n, half * dh)
        # Each token position's time heads see its sample's real frames.
        keys = (frames.reshape(b, 1, t).expand(b, n, t).reshape(b * n, t)
                if frames is not None else None)
        tm, time_maps = vm.attend_masked(time(q), time(k), time(v), keys)
        tm = tm.transpose(1, 2).reshape(b, n, t, (h - half) * dh).transpose(1, 2)
        return self.out(torch.cat([s, tm], 3)), (space_maps, time_maps)


class FactorisedBlock(nn.Module):
    """vivit.rs FactorisedBlock: norm1 -> attention -> residual; norm2 -> mlp -> residual."""

    def __init__(self, d, heads, mlp_ratio):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, eps=1e-5)
        self.attention = FactorisedAttention(d, heads)
        self.norm2 = nn.LayerNorm(d, eps=1e-5)
        self.mlp = Mlp(d, mlp_ratio)

    def forward(self, x, frames=None):
        context, maps = self.attention(self.norm1(x), frames)
        x = x + context
        return x + self.mlp(self.norm2(x)), maps


class SelfBlock(nn.Module):
    """gvt.rs SelfBlock: pre-LN masked self-attention, then Mlp(d, 2); dropout (0 in ViViT)."""

    def __init__(self, d, heads, dropout=0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, eps=1e-5)
        self.attention = MultiHeadAttention(d, heads)
        self.norm2 = nn.LayerNorm(d, eps=1e-5)
        self.mlp = Mlp(d, 2)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x, mask=None):
        h = self.norm1(x)
        a, _ = vm.mha_masked(self.attention, h, h, mask)
        x = x + self.dropout(a)
        return x + self.dropout(self.mlp(self.norm2(x)))


class Stream(nn.Module):
    """vivit.rs Stream: embed, pos_space, pos_time, blocks (heads), spatial / temporal
    (encoder), norm."""

    def __init__(self, c, shape):
        super().__init__()
        name, (w, h), (pw, ph) = shape
        d = c["dim"]
        heads = c["factorisation"] == "heads"
        self.embed = nn.Conv2d(3, d, (ph, pw), stride=(ph, pw))
        self.pos_space = nn.Parameter(torch.randn(1, 1, (w // pw) * (h // ph), d) * 0.02)
        self.pos_time = nn.Parameter(torch.randn(1, frames(c, name), 1, d) * 0.02)
        self.blocks = nn.ModuleList([FactorisedBlock(d, c["heads"], c["mlp_ratio"])
                                     for _ in range(c["depth"] if heads else 0)])
        self.spatial = nn.ModuleList([SelfBlock(d, c["heads"])
                                      for _ in range(0 if heads else c["depth"])])
        self.temporal = nn.ModuleList([SelfBlock(d, c["heads"])
                                       for _ in range(0 if heads else c["depth"])])
        self.norm = nn.LayerNorm(d, eps=1e-5)

    def forward(self, clip, frames=None, record=None):
        """clip [B, T, 3, H, W], frames [B, T] (1 real, 0 padding) -> [B, dim]; record:
        a list to which each factorised layer's (space, time) maps are appended."""
        b, t, ch, h, w = clip.shape
        patches = patch_linear([clip.reshape(b * t, ch, h, w)], [self.embed])
        _, d, gh, gw = patches.shape
        n = gh * gw
        tokens = patches.reshape(b, t, d, n).transpose(2, 3)  # [B, T, N, d]
        x = tokens + self.pos_space + self.pos_time.narrow(1, 0, t)
        for block in self.blocks:
            x, maps = block(x, frames)
            if record is not None:
                record.append(maps)
        # Mean over real frames (all frames without a mask).
        weights = frames if frames is not None else x.new_ones(b, t)
        real = weights.sum(1).reshape(b, 1)
        if len(self.spatial) == 0:
            per_frame = x.mean(2).reshape(b, t, d)
            summary = (per_frame * weights.reshape(b, t, 1)).sum(1).reshape(b, d) / real
        else:
            s = x.reshape(b * t, n, d)
            for block in self.spatial:
                s = block(s, None)
            f = s.mean(1).reshape(b, t, d)  # a frame's mean token
            for block in self.temporal:
                f = block(f, weights)
            summary = (f * weights.reshape(b, t, 1)).sum(1).reshape(b, d) / real
        return self.norm(summary)


class Vivit(nn.Module):
    def __init__(self, c):
        super().__init__()
        c = normalise(c)
        err = validate(c)
        if err:
            raise ValueError(f"invalid vivit configuration: {err}")
        self.c = c
        shapes = {s[0]: s for s in streams(c)}
        self.vision = Stream(c, shapes["vision"]) if "vision" in shapes else None
        self.tactile = Stream(c, shapes["tactile"]) if "tactile" in shapes else None
        self.head = nn.Linear(len(shapes) * c["dim"] + force_params(c), classes(c))

    def summaries(self, x, record=None):
        parts = []
        for name, s in (("vision", self.vision), ("tactile", self.tactile)):
            if s is None:
                continue
            if name not in x:
                raise KeyError(f"input {name} is missing")
            rec = None if record is None else record.setdefault(name, [])
            # Grasp-state clips carry no masks (summaries_and_force passes None); slip
            # windows pass each input's mask (x.mask(name)).
            mask = x.get(f"{name}.mask") if is_slip(self.c) else None
            parts.append(s(x[name], mask, rec))
        if not is_slip(self.c):
            if "force" not in x:
                raise KeyError("input force is missing")
            parts.append(x["force"])
        return torch.cat(parts, 1)

    def forward(self, x, record=None):
        """x {vision, tactile (+ .mask on slip windows), force on grasp states} -> logits."""
        return self.head(self.summaries(x, record))


def random_inputs(c, b, gen=None):
    """bench.rs random_batch: every input U(0, 1) at its longest; masks all real."""
    x = {}
    for name, (w, h), _ in streams(c):
        t = frames(c, name)
        x[name] = torch.rand(b, t, 3, h, w, generator=gen)
        if is_slip(c):
            x[f"{name}.mask"] = torch.ones(b, t)
    if not is_slip(c):
        x["force"] = torch.rand(b, force_params(c), generator=gen)
    return x


def describe(c, model):
    print(f"ViViT (vitac layout), samples {c['samples']['task']}, modality "
          f"{c['samples']['modality']}, factorisation {c['factorisation']}, dim {c['dim']}, "
          f"depth {c['depth']}, heads {c['heads']}"
          + (f", mlp {c['dim']}->{c['dim'] * c['mlp_ratio']}" if c["factorisation"] == "heads"
             else f", mlp {c['dim']}->{2 * c['dim']} (SelfBlock)"))
    for name, (w, h), (pw, ph) in streams(c):
        g = (w // pw, h // ph)
        print(f"  {name}: T <= {frames(c, name)}, {w}x{h} frames / {pw}x{ph} patches = "
              f"{g[0]}x{g[1]} = {g[0] * g[1]} tokens a frame")
    print(f"  head {model.head.in_features} -> {classes(c)}")


class Spec:
    name = "vivit"
    presets = PRESETS
    rust_params = RUST_PARAMS
    attention_help = ("mirror / explicit: the explicit path, as vitac; sdpa: the fused "
                      "kernel with the same masks (not the mirror)")
    normalise = staticmethod(normalise)
    build = staticmethod(lambda c: Vivit(c))
    random_inputs = staticmethod(random_inputs)
    flops = staticmethod(vitac_flops)
    describe = staticmethod(describe)

    @staticmethod
    def input_names(c):
        names = [s[0] for s in streams(c)]
        if is_slip(c):
            return names + [f"{n}.mask" for n in names]
        return names + ["force"]

    @staticmethod
    def head(c):
        return ("slip", 2) if is_slip(c) else ("grasp_state", 3)

    @staticmethod
    def selftest():
        selftest()


def tiny_slip(factorisation):
    """The Rust test's slip config: D0 at 16 x 12, 5 frames each, 4 x 3 patches, micro."""
    s = dict(slip()["samples"], vision_size=(16, 12), tactile_size=(16, 12),
             vision_frames=5, tactile_steps=5)
    return normalise(dict(micro(), samples=s, slip_grid=(4, 3), factorisation=factorisation))


def selftest():
    torch.manual_seed(0)
    with torch.no_grad():
        # vivit.rs slip_windows_give_two_logits_and_padding_changes_nothing
        for fact in FACTORISATIONS:
            c = tiny_slip(fact)
            assert validate(c) is None
            m = Vivit(c).eval()
            v, t = torch.rand(1, 3, 3, 12, 16), torch.rand(1, 5, 3, 12, 16)
            short = {"vision": v, "tactile": t}
            a = m(short)
            assert tuple(a.shape) == (1, 2)
            padded = {"vision": torch.cat([v, torch.rand(1, 2, 3, 12, 16)], 1),
                      "vision.mask": torch.tensor([[1.0, 1, 1, 0, 0]]), "tactile": t}
            assert _close(a, m(padded)) < 1e-4, fact
            # Beyond the Rust test: a batch of two windows of different real lengths
            # (both streams padded, garbage far from [0, 1]) gives each window's logits
            # alone; padding in the middle of a window is masked the same way.
            lens = [(2, 5), (4, 3)]
            clips = [(torch.rand(1, lv, 3, 12, 16), torch.rand(1, lt, 3, 12, 16))
                     for lv, lt in lens]
            alone = torch.cat([m({"vision": cv, "tactile": ct}) for cv, ct in clips])

            def pad(x, total):
                extra = torch.rand(1, total - x.shape[1], 3, 12, 16) * 50 + 20
                return torch.cat([x, extra], 1)

            def mask(n, total):
                return torch.tensor([[1.0] * n + [0.0] * (total - n)])

            batch = {"vision": torch.cat([pad(cv, 5) for cv, _ in clips]),
                     "vision.mask": torch.cat([mask(lv, 5) for lv, _ in lens]),
                     "tactile": torch.cat([pad(ct, 5) for _, ct in clips]),
                     "tactile.mask": torch.cat([mask(lt, 5) for _, lt in lens])}
            assert _close(alone, m(batch)) < 1e-4, fact
            # All-ones masks are the unmasked function (what a probe's masks are).
            full = {"vision": torch.rand(2, 5, 3, 12, 16), "tactile": torch.rand(2, 5, 3, 12, 16)}
            ones = dict(full, **{"vision.mask": torch.ones(2, 5), "tactile.mask": torch.ones(2, 5)})
            assert _close(m(full), m(ones)) < 1e-6
        taxels = normalise(dict(micro(), samples={"task": "slip", **vm.gvt_d1()}))
        assert "taxel" in validate(taxels)
        # vivit.rs both_factorisations_and_every_preset_give_three_logits
        for fact in FACTORISATIONS:
            c = normalise(dict(micro(), factorisation=fact))
            assert validate(c) is None
            assert tuple(Vivit(c).eval()(random_inputs(c, 2)).shape) == (2, 3)
        for name, c in PRESETS.items():
            assert validate(normalise(c)) is None, name
        p = normalise(paper())
        (w, h), (pw, ph) = p["samples"]["vision_size"], p["samples"]["vision_patch"]
        assert (w // pw) * (h // ph) == 100
        assert "half over space" in validate(normalise(dict(micro(), heads=3, dim=12)))
        # vivit.rs space_heads_stay_in_their_frame_and_time_heads_cross_frames
        a = FactorisedAttention(8, 2)
        x = torch.randn(1, 2, 3, 8)
        y = x.clone()
        y[:, 1] = torch.randn(1, 3, 8)

        def changed():
            return _close(a(x)[0][:, 0], a(y)[0][:, 0])

        assert changed() > 1e-4, "time heads carry frame 1 into frame 0"
        a.v.weight[4:] = 0.0  # the time heads' value outputs (torch weights are [out, in])
        a.v.bias[4:] = 0.0
        assert changed() < 1e-6, "space heads see frame 0 alone"
        # vivit.rs the_explained_forward_returns_each_layers_space_and_time_maps
        c = normalise(micro())
        m = Vivit(c).eval()
        x = random_inputs(c, 1)
        rec = {}
        assert _close(m(x), m(x, record=rec)) < 1e-5
        maps = [mp for name in rec for mp in rec[name]]
        assert len(maps) * 2 == 2 * 2 * c["depth"]
        for space, tmaps in maps:
            assert space.shape[0] == 4 and tmaps.shape[0] == 25 and tmaps.shape[2] == 4
            assert (space.sum(3) - 1).abs().max() < 1e-5
        rec = {}
        Vivit(dict(c, factorisation="encoder")).eval()(x, record=rec)
        assert not any(rec.values())
        # sdpa (fused, same masks) computes the same function.
        for fact in FACTORISATIONS:
            c = tiny_slip(fact)
            m = Vivit(c).eval()
            x = {"vision": torch.rand(2, 5, 3, 12, 16), "tactile": torch.rand(2, 5, 3, 12, 16),
                 "vision.mask": torch.tensor([[1.0, 1, 1, 0, 0], [1, 1, 1, 1, 1]]),
                 "tactile.mask": torch.tensor([[1.0, 1, 1, 1, 1], [1, 0, 0, 0, 0]])}
            ref = m(x)
            sc.ATTENTION = "sdpa"
            got = m(x)
            sc.ATTENTION = "mirror"
            assert _close(ref, got) < 1e-5
    # Layout: the presets' parameter counts are the Rust model's; encoder names.
    for name, n in RUST_PARAMS.items():
        got = vm.count_params(Vivit(PRESETS[name]))
        assert got == n, f"{name}: {got:,} parameters, vitac {n:,}"
    # ... and those of variants (`vitac export` of runs with these --set switches).
    mi, sl = micro(), slip()
    for c, n in [(dict(mi, factorisation="encoder"), 14_630),
                 (dict(mi, samples=dict(mi["samples"], modality="vision", force_params=2),
                       heads=6, dim=24, depth=2, mlp_ratio=3), 16_401),
                 (dict(sl, factorisation="encoder", dim=32, depth=2), 84_802),
                 (dict(sl, samples=dict(sl["samples"], modality="tactile", tactile_steps=6),
                       slip_grid=(7, 5), dim=32, depth=2), 31_234)]:
        got = vm.count_params(Vivit(c))
        assert got == n, f"{got:,} parameters, vitac {n:,}"
    enc = normalise(dict(micro(), factorisation="encoder"))
    names = set(Vivit(enc).state_dict())
    assert "vision.spatial.0.attention.query.weight" in names
    assert "vision.temporal.0.mlp.fc1.weight" in names and not any(".blocks." in k for k in names)
    # Every switch in train mode, one backward: every parameter gets a gradient.
    variants = [normalise(micro()), enc, tiny_slip("heads"), tiny_slip("encoder"),
                normalise(dict(micro(), samples=dict(micro()["samples"], modality="tactile",
                                                     force_params=2))),
                normalise(dict(slip(), samples=dict(slip()["samples"], modality="vision"),
                               dim=16, depth=1, heads=2, factorisation="encoder"))]
    for c in variants:
        vm.train_step_check(Spec, c)
        vm.roundtrip_check(Spec, c)
    print("selftest ok: ports of the vivit.rs unit tests (padding changes nothing, every "
          "preset, heads stay in their frame / position, explained maps), batches of windows "
          "of different lengths, sdpa = explicit with masks, preset parameter counts, every "
          "switch in train mode, safetensors round trip")


if __name__ == "__main__":
    vm.main(Spec, __doc__)
