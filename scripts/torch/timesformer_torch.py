#!/usr/bin/env python3
"""TimeSformer exactly as vitac builds it, in PyTorch: a mirror to check and time against.

Mirrors crates/vitac-models/src/models/timesformer.rs (Burn 0.22) and the blocks it
reuses: per stream a patch embedding (nn/patch.rs patch_linear: the stride = kernel
Conv2d `embed` as one matmul of patch rows, on the raw [0, 1] frames), learned space and
time positions, `depth` divided space-time blocks (nn/space_time.rs SpaceTimeBlock, from
strcmfnet_torch.py: fused attention at inference, explicit while training, as
MultiHeadAttention::forward_context), a LayerNorm on the stream's summary; the
summaries and the force parameters through Linear(streams * dim + P, 3).

Summaries (`summary`): `frame-cls` (a CLS token per frame, one more spatial position:
in its frame's space attention and, as a token position, in the time attention;
averaged over frames), `single-cls` (one CLS, replicated into every frame's space
attention and its T outputs averaged, kept out of the time attention, through the MLP;
position pos_space[..., 0], no time position), `mean` (every token averaged).

Usage (torch only; see README.md):
  python timesformer_torch.py --preset small                # layout, params, FLOPs
  python timesformer_torch.py --preset micro --set summary=single-cls --set inputs.modality=vision
  python timesformer_torch.py --weights RUN.safetensors --probe PROBE.safetensors
  python timesformer_torch.py --preset small --bench --threads 2
  python timesformer_torch.py --selftest
Options as strcmfnet_torch.py's (--set KEY=VALUE, dotted keys reach `inputs.*`;
--weights, --probe, --tol, --threads, --bench, --runs, --warmup, --train-steps,
--compile, --attention mirror|explicit|sdpa, --no-flops, --json-only). The last line
printed is one JSON object {"preset", "params", "gflops", "b1_p50_ms", "b1_p99_ms",
"train_b8_ms", ...}; gflops_vitac_formula is the port of TimesformerConfig::flops().

Inputs (a probe's, the Rust forward's): `vision`, `tactile` [B, T, 3, H, W] in [0, 1]
(the present streams of inputs.modality; (w, h) = inputs.vision_size / tactile_size),
`force` [B, inputs.force_params] already standardised. All are required, as the Rust
forward's InputError says; T must be inputs.frames (pos_time is not cut).
"""
import os
import sys

import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import strcmfnet_torch as sc  # noqa: E402
import video_mirror as vm  # noqa: E402
from video_mirror import SpaceTimeBlock, patch_linear, _close  # noqa: E402

SUMMARIES = ("single-cls", "frame-cls", "mean")


def small():
    """TimesformerConfig::small: STR-CMFNet's small clips, width 96, 4 blocks, 4 heads."""
    return dict(inputs=dict(vm.GRASP["small"]), dim=96, depth=4, heads=4, mlp_ratio=2,
                summary="frame-cls", lr=5e-4, batch_size=8)


def micro():
    """TimesformerConfig::micro: STR-CMFNet's micro clips, width 16, 1 block, 2 heads."""
    return dict(small(), inputs=dict(vm.GRASP["micro"]), dim=16, depth=1, heads=2)


PRESETS = {"small": small(), "micro": micro()}
FIELDS = ("inputs", "dim", "depth", "heads", "mlp_ratio", "summary", "lr", "batch_size")
# Burn's num_params of the presets (`vitac export` of 1-epoch runs).
RUST_PARAMS = {"small": 1_047_366, "micro": 12_486}


def normalise(c):
    c = dict(c)
    c.pop("model", None)
    missing = [k for k in FIELDS if k not in c]
    extra = [k for k in c if k not in FIELDS]
    if missing or extra:
        raise ValueError(f"config: missing fields {missing}, unknown fields {extra}")
    c["inputs"] = vm.grasp_inputs(c["inputs"])
    if c["summary"] not in SUMMARIES:
        raise ValueError(f"config: summary = {c['summary']!r}, expected one of {SUMMARIES}")
    return c


def validate(c):
    """TimesformerConfig::validate: None, or the Rust message."""
    if c["heads"] == 0 or c["dim"] % c["heads"]:
        return f"dim {c['dim']} does not split into {c['heads']} heads"
    if c["depth"] == 0 or c["mlp_ratio"] == 0:
        return "depth and mlp_ratio must be positive"
    return vm.patch_fit_error(vm.clip_shapes(c["inputs"]))


def vitac_flops(c):
    """Port of TimesformerConfig::flops() (batch 1, 2 per multiply-add)."""
    d, t = float(c["dim"]), float(c["inputs"]["frames"])
    f = 0.0
    for _, (w, h), (pw, ph) in vm.clip_shapes(c["inputs"]):
        n = float((w // pw) * (h // ph)) + float(c["summary"] != "mean")
        f += 2.0 * t * n * (3 * pw * ph) * d

        def attn(tokens, length):
            return 2.0 * tokens * (4.0 * d * d + 2.0 * length * d)

        f += c["depth"] * (attn(t * n, n) + attn(t * n, t)
                           + 2.0 * t * n * 2.0 * d * d * c["mlp_ratio"])
    return f


def single_cls_block(block, cls, x):
    """timesformer.rs single_cls_block: cls [B, d], patches [B, T, d, 1, n] -> the same;
    time attention over the patches first, then space with the CLS, then the MLP."""
    b, t, d, _, n = x.shape
    per_time = x.permute(0, 4, 1, 2, 3).reshape(b * n, t, d)  # [Bn, T, d]
    normed = block.norm_time(per_time)
    per_time = per_time + block.time.forward_context(normed, normed)
    frames = per_time.reshape(b, n, t, d).transpose(1, 2).reshape(b * t, n, d)
    replicated = cls.reshape(b, 1, 1, d).expand(b, t, 1, d).reshape(b * t, 1, d)
    tokens = torch.cat([replicated, frames], 1)  # [BT, 1 + n, d]
    normed = block.norm_space(tokens)
    tokens = tokens + block.space.forward_context(normed, normed)
    cls = tokens.narrow(1, 0, 1).reshape(b, t, d).mean(1).reshape(b, d)
    patches = tokens.narrow(1, 1, n)
    patches = patches + block.mlp(block.norm_mlp(patches))
    cls = cls + block.mlp(block.norm_mlp(cls))
    x = patches.reshape(b, t, n, d).transpose(2, 3).reshape(b, t, d, 1, n)
    return cls, x


class Stream(nn.Module):
    """timesformer.rs Stream: embed, pos_space [1, 1, d, 1, tokens], pos_time
    [1, T, d, 1, 1], cls [1, 1, d, 1, 1] (not with `mean`), blocks, norm."""

    def __init__(self, c, size, patch):
        super().__init__()
        d = c["dim"]
        (w, h), (pw, ph) = size, patch
        with_cls = c["summary"] != "mean"
        tokens = (w // pw) * (h // ph) + int(with_cls)
        self.embed = nn.Conv2d(3, d, (ph, pw), stride=(ph, pw))
        self.pos_space = nn.Parameter(torch.randn(1, 1, d, 1, tokens) * 0.02)
        self.pos_time = nn.Parameter(torch.randn(1, c["inputs"]["frames"], d, 1, 1) * 0.02)
        self.register_parameter(
            "cls", nn.Parameter(torch.randn(1, 1, d, 1, 1) * 0.02) if with_cls else None)
        self.summary = c["summary"]
        self.blocks = nn.ModuleList([SpaceTimeBlock(d, c["heads"], c["mlp_ratio"])
                                     for _ in range(c["depth"])])
        self.norm = nn.LayerNorm(d, eps=1e-5)

    def forward(self, clip, record=None):
        """clip [B, T, 3, H, W] -> [B, dim]; record: a list to which every block's
        (space, time) maps are appended (forward_recording: the explicit path; the
        single CLS records nothing)."""
        b, t, ch, h, w = clip.shape
        patches = patch_linear([clip.reshape(b * t, ch, h, w)], [self.embed])
        _, d, gh, gw = patches.shape
        if self.summary == "single-cls":
            n = gh * gw
            pos = self.pos_space
            cls = (self.cls + pos.narrow(4, 0, 1)).reshape(1, d).expand(b, d)
            x = patches.reshape(b, t, d, 1, n) + pos.narrow(4, 1, n) + self.pos_time
            for block in self.blocks:
                cls, x = single_cls_block(block, cls, x)
            return self.norm(cls)
        # Tokens as a 1 x n grid: a CLS token is one more spatial position.
        x = patches.reshape(b, t, d, 1, gh * gw)
        if self.cls is not None:
            x = torch.cat([self.cls.expand(b, t, d, 1, 1), x], 4)
        x = x + self.pos_space + self.pos_time
        for block in self.blocks:
            if record is None:
                x = block(x)
            else:
                x, space, tmaps = block(x, weights=True)
                record.append((space, tmaps))
        n = x.shape[4]
        tokens = x.reshape(b, t, d, n).transpose(2, 3)  # [B, T, n, d]
        if self.cls is not None:
            summary = tokens.narrow(2, 0, 1).reshape(b, t, d).mean(1)
        else:
            summary = tokens.reshape(b, t * n, d).mean(1)
        return self.norm(summary.reshape(b, d))


class Timesformer(nn.Module):
    def __init__(self, c):
        super().__init__()
        c = normalise(c)
        err = validate(c)
        if err:
            raise ValueError(f"invalid timesformer configuration: {err}")
        self.c = c
        shapes = {name: (size, patch) for name, size, patch in vm.clip_shapes(c["inputs"])}
        self.vision = Stream(c, *shapes["vision"]) if "vision" in shapes else None
        self.tactile = Stream(c, *shapes["tactile"]) if "tactile" in shapes else None
        width = len(shapes) * c["dim"] + c["inputs"]["force_params"]
        self.head = nn.Linear(width, 3)

    def summaries(self, x, record=None):
        """str_cmfnet.rs summaries_and_force: [vision, tactile, force]."""
        parts = []
        for name, s in (("vision", self.vision), ("tactile", self.tactile)):
            if s is not None:
                if name not in x:
                    raise KeyError(f"input {name} is missing")
                parts.append(s(x[name], None if record is None else record.setdefault(name, [])))
        if "force" not in x:
            raise KeyError("input force is missing")
        parts.append(x["force"])
        return torch.cat(parts, 1)

    def forward(self, x, record=None):
        """x {vision, tactile: [B, T, 3, H, W], force: [B, P]} -> logits [B, 3]."""
        return self.head(self.summaries(x, record))


def random_inputs(c, b, gen=None):
    """bench.rs random_batch: every input U(0, 1)."""
    s = c["inputs"]
    x = {name: torch.rand(b, s["frames"], 3, size[1], size[0], generator=gen)
         for name, size, _ in vm.clip_shapes(s)}
    x["force"] = torch.rand(b, s["force_params"], generator=gen)
    return x


def describe(c, model):
    s = c["inputs"]
    print(f"TimeSformer (vitac layout), T = {s['frames']}, modality {s['modality']}, "
          f"force params {s['force_params']}, dim {c['dim']}, depth {c['depth']}, heads "
          f"{c['heads']}, mlp {c['dim']}->{c['dim'] * c['mlp_ratio']}, summary {c['summary']}")
    for name, (w, h), (pw, ph) in vm.clip_shapes(s):
        g = (w // pw, h // ph)
        print(f"  {name}: {w}x{h} frames / {pw}x{ph} patches = {g[0]}x{g[1]} = "
              f"{g[0] * g[1]} tokens a frame" + (" + CLS" if c["summary"] != "mean" else ""))
    print(f"  head {model.head.in_features} -> 3")


class Spec:
    name = "timesformer"
    presets = PRESETS
    rust_params = RUST_PARAMS
    attention_help = ("mirror: fused in the space-time blocks at inference, explicit while "
                      "training, as vitac; explicit / sdpa everywhere")
    normalise = staticmethod(normalise)
    build = staticmethod(lambda c: Timesformer(c))
    random_inputs = staticmethod(random_inputs)
    flops = staticmethod(vitac_flops)
    describe = staticmethod(describe)

    @staticmethod
    def input_names(c):
        return [n for n, _, _ in vm.clip_shapes(c["inputs"])] + ["force"]

    @staticmethod
    def head(c):
        return "grasp_state", 3

    @staticmethod
    def selftest():
        selftest()


def selftest():
    torch.manual_seed(0)
    mc = normalise(micro())
    # timesformer.rs every_summary_gives_three_logits
    with torch.no_grad():
        for summary in SUMMARIES:
            c = dict(mc, summary=summary)
            assert validate(c) is None
            assert tuple(Timesformer(c).eval()(random_inputs(c, 2)).shape) == (2, 3)
    assert validate(normalise(small())) is None
    assert "does not split" in validate(dict(mc, heads=3))
    # timesformer.rs the_explained_forward_returns_each_blocks_maps_with_the_cls_as_lead
    # (plus: mirror / explicit / sdpa attention give the same logits)
    with torch.no_grad():
        for summary in ["frame-cls", "mean", "single-cls"]:
            c = dict(mc, summary=summary)
            m = Timesformer(c).eval()
            x = random_inputs(c, 1)
            rec = {}
            explained = m(x, record=rec)
            outs = []
            for mode in ["mirror", "explicit", "sdpa"]:
                sc.ATTENTION = mode
                outs.append(m(x))
            sc.ATTENTION = "mirror"
            assert max(_close(outs[0], o) for o in outs[1:] + [explained]) < 1e-5, summary
            maps = [mp for name in rec for mp in rec[name]]
            if summary == "single-cls":
                assert not maps
                continue
            assert len(maps) * 2 == 2 * c["depth"] * 2
            lead = int(summary == "frame-cls")
            grid = 5 * 5
            space, tmaps = rec["vision"][0]
            assert tuple(space.shape) == (4, 2, lead + grid, lead + grid)
            assert tuple(tmaps.shape) == (lead + grid, 2, 4, 4)
    # timesformer.rs the_single_cls_summary_reads_every_frame_in_no_order
    with torch.no_grad():
        c = dict(mc, summary="single-cls")
        stream = Timesformer(c).vision.eval()
        stream.pos_time.zero_()
        w, h = c["inputs"]["vision_size"]
        clip = torch.rand(1, 4, 3, h, w)
        a, b = stream(clip), stream(clip.flip(1))
        assert _close(a, b) < 1e-4, "frame order changed the single CLS"
        other = clip.clone()
        other[:, 3] = 0.0
        assert _close(a, stream(other)) > 1e-4, "the last frame counts"
    # Layout: the presets' parameter counts are the Rust model's; names and shapes.
    for name, n in RUST_PARAMS.items():
        got = vm.count_params(Timesformer(PRESETS[name]))
        assert got == n, f"{name}: {got:,} parameters, vitac {n:,}"
    # ... and those of micro variants (`vitac export` of runs with these --set switches).
    for kw, inputs, n in [(dict(summary="single-cls"), {}, 12_486),
                          (dict(summary="mean"), dict(modality="vision"), 6_214),
                          (dict(summary="single-cls"), dict(modality="tactile", force_params=2),
                           6_249),
                          (dict(heads=4, depth=2, mlp_ratio=3), dict(vision_patch=(7, 7), frames=3),
                           21_222)]:
        c = normalise(dict(mc, **kw, inputs=dict(mc["inputs"], **inputs)))
        got = vm.count_params(Timesformer(c))
        assert got == n, f"{kw} {inputs}: {got:,} parameters, vitac {n:,}"
    m = Timesformer(mc)
    assert tuple(m.vision.pos_space.shape) == (1, 1, 16, 1, 26)
    assert tuple(Timesformer(dict(mc, summary="mean")).vision.pos_space.shape) == (1, 1, 16, 1, 25)
    assert "vision.cls" not in Timesformer(dict(mc, summary="mean")).state_dict()
    vis = normalise(dict(mc, inputs=dict(mc["inputs"], modality="vision", force_params=2)))
    mv = Timesformer(vis)
    assert mv.tactile is None and mv.head.in_features == 16 + 2
    # Ragged patches (frames that do not split evenly: pixels beyond the last patch
    # dropped, as patch_rows does) and every summary in train mode with gradients.
    ragged = normalise(dict(mc, inputs=dict(mc["inputs"], vision_patch=(7, 7))))
    # Every parameter reaches the logits with every summary (the single CLS too: its
    # blocks run time attention before the space attention the CLS reads).
    for summary in SUMMARIES:
        for base in (ragged, vis):
            vm.train_step_check(Spec, dict(base, summary=summary))
    # The fused path at inference equals the explicit path in training mode's graph.
    c = dict(mc, summary="single-cls")
    m = Timesformer(c).eval()
    x = random_inputs(c, 2)
    a = m(x)
    with torch.no_grad():
        assert _close(a, m(x)) < 1e-5
    # safetensors round trip, strict names
    for summary in SUMMARIES:
        names = vm.roundtrip_check(Spec, dict(mc, summary=summary))
        assert ("vision.cls" in names) == (summary != "mean")
    print("selftest ok: ports of the timesformer.rs unit tests (every summary, explained maps, "
          "single-CLS order invariance), preset parameter counts, every summary in train mode, "
          "safetensors round trip")


if __name__ == "__main__":
    vm.main(Spec, __doc__)
