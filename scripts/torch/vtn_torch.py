#!/usr/bin/env python3
"""VTN exactly as vitac builds it, in PyTorch: a mirror to check and time against.

Mirrors crates/vitac-models/src/models/vtn.rs (Burn 0.22): the same parameter names (the
Rust struct fields, which `vitac export` writes), shapes and count, the same operator
sequence (convolutional branches of 3x3 convolutions, ReLU and 2x2 max pools, an
adaptive average to a fixed grid, flattened and L2-normalised; the LSTM baseline's
last hidden state; quality judgers whose expected score lambda = P(good) + 0.5
P(medium), detached, sets the adaptive dropout of the fusion layer's inputs: keep
probability 1 - (1 - lambda) exp(-Z_i), Z_i = s_i / max s, s_i = sum_k |W_ki|; a
Bernoulli keep mask in training, the keep probability at inference; three FC + ReLU;
object and hardness heads, then the judgers' logits), the same inputs and the timing
protocol of `vitac bench`. The export / probe / bench / CLI harness is
vtfsa_torch.py's, the LSTM cnn_lstm_torch.py's port of burn::nn::Lstm.

Usage (a venv outside the repo with `pip install torch numpy`; nothing else):
  python vtn_torch.py --preset paper                      # layout, params, FLOPs
  python vtn_torch.py --preset micro --set adaptive_dropout=false --set modality=vision
  python vtn_torch.py --weights RUN.safetensors --probe PROBE.safetensors
  python vtn_torch.py --preset paper --bench --threads 2
  python vtn_torch.py --selftest                          # ports of the Rust unit tests
Options as vtfsa_torch.py's. A preset (not an export) is built as `vitac bench` builds
it, after fit_to_data on bench.rs's synthetic facts: 10 object classes, 8 sensors (a
GelSight image's width for `gelsight`); an export carries the data's (material: 27
classes, 10 sensors).

Inputs, as the Rust forward receives them (what a probe holds): `vision` [B, 1, 3, H,
W] in [0, 1] (the camera at the image moment); `tactile` [B, 1, rows, sensors] (the
force sensors' image, standardised and, with `filter`, median filtered by the engine:
the model does not filter) or, `tactile_source: gelsight`, [B, 1, 3, H, W].
Heads: object, hardness, and with the judgers (adaptive_dropout, both modalities)
vision_quality, tactile_quality.

Adaptive dropout: the Rust forward draws the Bernoulli mask when its tensors are on
the autodiff device (training) and scales by the keep probability otherwise (eval,
validation, `vitac export`'s probe, Grad-CAM); here model.train() / model.eval().

Timing protocol: vtfsa_torch.py's (bench.rs), loss = the sum of every head's
cross-entropy (judgers included), nothing frozen (the bench step freezes nothing;
`Vtn.freeze(["judgers"])` / `["recognition"]` mirrors the training stages).
"""
import copy
import json
import os
import sys
from collections import OrderedDict

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from strcmfnet_torch import count_params  # noqa: E402
from vtfsa_torch import (  # noqa: E402
    Spec, _close, check_enum, check_fields, main_for, model_from_export, write_safetensors)
from cnn_lstm_torch import BurnLstm  # noqa: E402

# ----------------------------------------------------------------------------
# Configuration: VtnConfig, its serde names and defaults. Sizes are (w, h).
# ----------------------------------------------------------------------------
HOLD_START = {"phase": "hold", "end": False}
ENTROPY_GRADE = {"entropy": {"m": 2, "r_factor": 0.25, "r_absolute": 0.08,
                             "templates": "shared", "matching": "at-most"},
                 "bounds": [0.15, 0.85]}
# VtnConfig::paper(): 64 x 48 camera, the 50 x 10 tactile image, convs 16-32-64 and
# 16-32, FC 256-128-64, SGD lr 0.01, batch 8.
PAPER = dict(
    vision_size=(64, 48), tactile_source="force-array", image_moment=HOLD_START,
    tactile_rows=50, filter=True, adaptive_dropout=True, tactile_quality="entropy",
    tactile_grade=ENTROPY_GRADE, modality="both", vision_channels=[16, 32, 64],
    tactile_channels=[16, 32], fc=[256, 128, 64], lstm_hidden=0, object_classes=0,
    sensors=10, lr=1e-2, batch_size=8,
)
SERDE_DEFAULTS = dict(tactile_source="force-array", image_moment=HOLD_START,
                      tactile_quality="entropy", tactile_grade=ENTROPY_GRADE, lstm_hidden=0,
                      object_classes=0, sensors=0)
PRESETS = {
    "paper": PAPER,
    "gelsight": dict(PAPER, tactile_source="gelsight", image_moment={"phase": "lift", "end": True},
                     filter=False, tactile_quality="dataset"),
    "lstm": dict(PAPER, modality="tactile", filter=False, adaptive_dropout=False, lstm_hidden=64),
    "micro": dict(PAPER, vision_size=(32, 24), tactile_rows=20, vision_channels=[4, 4, 8],
                  tactile_channels=[4, 8], fc=[16, 16, 8]),
}
VISION_GRID = (3, 4)
TACTILE_GRID = (4, 2)
# Burn's num_params of exports (short runs on `material`: 27 object classes, 10 sensors,
# or a copy cut to 8 sensors; on `bottle`: 3 classes, `sensors` = the GelSight image's
# width), for the self-test.
DATA_PARAMS = [  # (preset, switches with the data's object_classes / sensors, num_params)
    ("paper", dict(object_classes=27, sensors=10), 365_348),
    ("gelsight", dict(object_classes=3, sensors=64), 364_364),
    ("lstm", dict(object_classes=27, sensors=10), 79_198),
    ("lstm", dict(object_classes=27, sensors=8), 78_686),
    ("micro", dict(object_classes=27, sensors=10), 5_524),
    ("micro", dict(object_classes=27, sensors=10, adaptive_dropout=False, filter=False), 4_146),
    ("micro", dict(object_classes=27, sensors=10, modality="vision"), 2_786),
    ("micro", dict(object_classes=27, sensors=10, modality="tactile"), 2_054),
    ("micro", dict(object_classes=27, sensors=10, lstm_hidden=6), 4_692),
    ("micro", dict(object_classes=27, sensors=8, lstm_hidden=6), 4_644),
    ("micro", dict(object_classes=3, sensors=32, tactile_source="gelsight",
                   tactile_quality="dataset", filter=False,
                   image_moment={"phase": "lift", "end": True}), 5_452),
]


def normalise_config(c):
    c = copy.deepcopy(dict(c))
    c.pop("model", None)
    for k, v in SERDE_DEFAULTS.items():
        c.setdefault(k, copy.deepcopy(v))
    check_fields(c, PAPER, "vtn")
    c["vision_size"] = tuple(int(x) for x in c["vision_size"])
    for k in ("vision_channels", "tactile_channels", "fc"):
        c[k] = [int(x) for x in c[k]]
    check_enum(c, "tactile_source", ("force-array", "gelsight"))
    check_enum(c, "tactile_quality", ("entropy", "dataset"))
    check_enum(c, "modality", ("both", "vision", "tactile"))
    return c


def has_vision(c):
    return c["modality"] != "tactile"


def has_tactile(c):
    return c["modality"] != "vision"


def judged(c):
    return c["adaptive_dropout"] and c["modality"] == "both"


def vision_features(c):
    return c["vision_channels"][-1] * VISION_GRID[0] * VISION_GRID[1]


def tactile_cnn_features(c):
    return c["tactile_channels"][-1] * TACTILE_GRID[0] * TACTILE_GRID[1]


def tactile_features(c):
    return c["lstm_hidden"] or tactile_cnn_features(c)


def validate(c):
    """Port of VtnConfig::validate (the tactile grade's own checks left out)."""
    if len(c["vision_channels"]) != 3 or len(c["tactile_channels"]) != 2:
        return ("the visual branch has 3 convolutions and the tactile one 2 (section 3), found "
                f"{len(c['vision_channels'])} and {len(c['tactile_channels'])}")
    if len(c["fc"]) != 3:
        return f"VTN has 3 fully connected layers, found {len(c['fc'])}"
    if 0 in c["vision_channels"] + c["tactile_channels"] + c["fc"]:
        return "every width must be positive"
    if c["tactile_source"] == "gelsight" and c["lstm_hidden"] > 0:
        return "the LSTM baseline reads the force sensors' series, not GelSight images"
    if c["tactile_source"] == "force-array" and (c["tactile_rows"] < 5 or c["sensors"] < 4):
        return (f"the tactile image needs at least 5 rows and 4 sensors, found "
                f"{c['tactile_rows']} x {c['sensors']}")
    if c["vision_size"][0] < 8 or c["vision_size"][1] < 8:
        return f"vision_size {c['vision_size']} must be at least 8 x 8"
    return None


def heads(c):
    h = [("object", max(c["object_classes"], 1)), ("hardness", 3)]
    if judged(c):
        h += [("vision_quality", 3), ("tactile_quality", 3)]
    return h


def vitac_flops(c):
    """Port of VtnConfig::flops."""
    w, h = c["vision_size"]
    f = 0.0

    def branch(channels, px, cin):
        nonlocal f
        for ch in channels:
            f += 2.0 * 9.0 * cin * ch * px
            px //= 4
            cin = ch
    sensors = max(c["sensors"], 1)
    for k in range(2 if judged(c) else 1):
        if has_vision(c):
            branch(c["vision_channels"], w * h, 3)
        if has_tactile(c) and (c["lstm_hidden"] == 0 or k == 1):
            if c["tactile_source"] == "force-array":
                branch(c["tactile_channels"], c["tactile_rows"] * sensors, 1)
            else:
                branch(c["tactile_channels"], w * h, 3)
    hid, rows = float(c["lstm_hidden"]), float(c["tactile_rows"])
    if has_tactile(c) and c["lstm_hidden"] > 0:
        f += 2.0 * 4.0 * hid * (sensors + hid) * rows
    cin = (vision_features(c) if has_vision(c) else 0) + (tactile_features(c) if has_tactile(c)
                                                          else 0)
    for ch in c["fc"]:
        f += 2.0 * cin * ch
        cin = ch
    return f


def fit_synthetic(c):
    """VtnConfig::fit_to_data on bench.rs's synthetic facts: the object head's classes
    (no names: 10) and the tactile input's last dimension (8 sensors; a GelSight image's
    width)."""
    c = dict(c)
    c["object_classes"] = 10
    c["sensors"] = 8 if c["tactile_source"] == "force-array" else c["vision_size"][0]
    return c


# ----------------------------------------------------------------------------
# Blocks (vtn.rs)
# ----------------------------------------------------------------------------
class ConvBranch(nn.Module):
    """3x3 convolutions (padding 1, bias), each ReLU then a 2x2 max pool; an adaptive
    average to `grid` (rows, columns), flattened: [B, C, H, W] -> [B, c_last g0 g1]."""

    def __init__(self, cin, channels, grid):
        super().__init__()
        convs, i = [], cin
        for ch in channels:
            convs.append(nn.Conv2d(i, ch, 3, padding=1))
            i = ch
        self.convs = nn.ModuleList(convs)
        self.pool = nn.MaxPool2d(2, stride=2)
        self.grid = nn.AdaptiveAvgPool2d(grid)

    def maps(self, x):
        for conv in self.convs:
            x = self.pool(F.relu(conv(x)))
        return x

    def pooled(self, maps):
        x = self.grid(maps)
        return x.reshape(x.shape[0], -1)

    def forward(self, x):
        return self.pooled(self.maps(x))


class Judger(nn.Module):
    """A branch-shaped CNN and a good / medium / poor classifier; lambda = P(good) +
    0.5 P(medium) of the detached logits."""

    def __init__(self, cnn, features):
        super().__init__()
        self.cnn = cnn
        self.classifier = nn.Linear(features, 3)

    def forward(self, x):
        logits = self.classifier(self.cnn(x))
        p = torch.softmax(logits.detach(), 1)
        scores = logits.new_tensor([1.0, 0.5, 0.0]).reshape(1, 3)
        return logits, (p * scores).sum(1)


def l2_normalise(x):  # eq. 15
    return x / (x.pow(2).sum(1, keepdim=True).sqrt() + 1e-8)


def keep_probability(lam, weights):
    """1 - p of adaptive dropout: lambda [B] of a modality and the fusion layer's
    weights of its features in torch's layout [out, F] -> [B, F]."""
    f = weights.shape[1]
    b = lam.shape[0]
    strength = weights.detach().abs().sum(0).reshape(1, f)  # s_i
    mx = strength.max(1, keepdim=True).values + 1e-12
    z = strength / mx
    p = (1.0 - lam.detach()).reshape(b, 1) * torch.exp(-z)
    return 1.0 - p


# ----------------------------------------------------------------------------
# The model (vtn.rs Vtn::new / forward_inner)
# ----------------------------------------------------------------------------
class Vtn(nn.Module):
    def __init__(self, c):
        super().__init__()
        c = normalise_config(c)
        err = validate(c)
        if err:
            raise ValueError(f"invalid vtn configuration: {err}")
        self.c = c
        tch = 1 if c["tactile_source"] == "force-array" else 3

        def vision():
            return ConvBranch(3, c["vision_channels"], VISION_GRID)

        def tactile():
            return ConvBranch(tch, c["tactile_channels"], TACTILE_GRID)
        cin = ((vision_features(c) if has_vision(c) else 0)
               + (tactile_features(c) if has_tactile(c) else 0))
        self.vision_branch = vision() if has_vision(c) else None
        self.tactile_branch = tactile() if has_tactile(c) and c["lstm_hidden"] == 0 else None
        self.tactile_lstm = (BurnLstm(max(c["sensors"], 1), c["lstm_hidden"])
                             if has_tactile(c) and c["lstm_hidden"] > 0 else None)
        self.vision_judger = Judger(vision(), vision_features(c)) if judged(c) else None
        self.tactile_judger = Judger(tactile(), tactile_cnn_features(c)) if judged(c) else None
        fc = []
        for w in c["fc"]:
            fc.append(nn.Linear(cin, w))
            cin = w
        self.fc = nn.ModuleList(fc)
        self.object_head = nn.Linear(cin, max(c["object_classes"], 1))
        self.hardness_head = nn.Linear(cin, 3)
        self.frozen = set()

    PARTS = {"judgers": ("vision_judger", "tactile_judger"),
             "recognition": ("vision_branch", "tactile_branch", "tactile_lstm", "fc",
                             "object_head", "hardness_head")}

    def freeze(self, parts):
        """Frozen parts get no gradient (the training stages)."""
        self.frozen = set(parts)
        for part, names in self.PARTS.items():
            for n in names:
                m = getattr(self, n)
                if m is not None:
                    for p in m.parameters():
                        p.requires_grad_(part not in self.frozen)
        return self

    def features(self, x):
        f = {}
        if self.vision_branch is not None:
            img = x["vision"]
            b, _, ch, h, w = img.shape
            img = img.reshape(b, ch, h, w)
            f["vision"] = l2_normalise(self.vision_branch(img))
            f["vision_judged"] = self.vision_judger(img) if self.vision_judger is not None else None
        if has_tactile(self.c):
            img = x["tactile"]
            if self.c["tactile_source"] == "gelsight":
                b, _, ch, h, w = img.shape
                img = img.reshape(b, ch, h, w)
            if self.tactile_branch is not None:
                feats = self.tactile_branch(img)
            else:
                b, _, rows, sensors = img.shape
                feats = self.tactile_lstm(img.reshape(b, rows, sensors))[1][1]  # state.hidden
            f["tactile"] = l2_normalise(feats)
            f["tactile_judged"] = (self.tactile_judger(img) if self.tactile_judger is not None
                                   else None)
        return f

    def fusion_input(self, vision, tactile, sampled):
        """[(features, lambda or None)] of the present modalities -> [B, F_v + F_t];
        sampled: a Bernoulli keep mask (training), else the keep probability."""
        w = self.fc[0].weight  # [out, F_v + F_t]
        parts, offset = [], 0
        for item in (vision, tactile):
            if item is None:
                continue
            feat, lam = item
            b, n = feat.shape
            if lam is not None and self.c["adaptive_dropout"]:
                keep = keep_probability(lam, w[:, offset:offset + n])
                if sampled:
                    u = torch.rand(b, n, dtype=feat.dtype, device=feat.device)
                    feat = feat * (u < keep).to(feat.dtype)
                else:
                    feat = feat * keep
            parts.append(feat)
            offset += n
        return torch.cat(parts, 1)

    def forward(self, x, sampled=None):
        """x: {"vision", "tactile"} -> {object, hardness[, vision_quality, tactile_quality]};
        sampled (default: self.training) draws the dropout mask."""
        f = self.features(x)

        def lam(key):
            j = f.get(key)
            return j[1] if j is not None else None
        vision = (f["vision"], lam("vision_judged")) if "vision" in f else None
        tactile = (f["tactile"], lam("tactile_judged")) if "tactile" in f else None
        h = self.fusion_input(vision, tactile, self.training if sampled is None else sampled)
        for layer in self.fc:
            h = F.relu(layer(h))
        out = OrderedDict(object=self.object_head(h), hardness=self.hardness_head(h))
        if f.get("vision_judged") is not None:
            out["vision_quality"] = f["vision_judged"][0]
        if f.get("tactile_judged") is not None:
            out["tactile_quality"] = f["tactile_judged"][0]
        return out


def random_inputs(c, b, gen=None):
    """bench.rs random_batch: every input U(0, 1), tactile [B, 1, rows, sensors]."""
    x = {}
    w, h = c["vision_size"]
    if has_vision(c):
        x["vision"] = torch.rand(b, 1, 3, h, w, generator=gen)
    if has_tactile(c):
        x["tactile"] = (torch.rand(b, 1, c["tactile_rows"], max(c["sensors"], 1), generator=gen)
                        if c["tactile_source"] == "force-array"
                        else torch.rand(b, 1, 3, h, w, generator=gen))
    return x


def describe(c, model):
    print(f"VTN (vitac layout): modality {c['modality']}, camera {c['vision_size'][0]}x"
          f"{c['vision_size'][1]}, tactile "
          + (f"{c['tactile_rows']} x {c['sensors']} force image" if c["tactile_source"] ==
             "force-array" else "GelSight image")
          + f", filter {c['filter']} (in the engine), adaptive dropout {c['adaptive_dropout']}"
          f" (judgers: {judged(c)})")
    print(f"  branches: vision convs {c['vision_channels']} -> {vision_features(c)}, tactile "
          + (f"LSTM {c['lstm_hidden']}" if c["lstm_hidden"] else
             f"convs {c['tactile_channels']} -> {tactile_cnn_features(c)}")
          + f"; FC {c['fc']}; heads " + ", ".join(f"{h} {k}" for h, k in heads(c)))


# ----------------------------------------------------------------------------
# Self-test: ports of the Rust unit tests (vtn.rs)
# ----------------------------------------------------------------------------
def fitted(c):  # vtn.rs tests' fitted(): head classes [5, 3, 3, 3]
    return dict(normalise_config(c), object_classes=5)


def selftest():
    torch.manual_seed(0)
    micro = fitted(PRESETS["micro"])
    # vtn.rs keep_probabilities_follow_lambda_and_connection_strength (Burn's [in, out]
    # weights [[1, -1], [0.5, 0.5]] are torch's [out, in] transposed).
    w = torch.tensor([[1.0, -1.0], [0.5, 0.5]]).t()
    keep = keep_probability(torch.tensor([1.0, 0.0, 0.5]), w)
    e = lambda z: torch.exp(torch.tensor(-z)).item()  # noqa: E731
    expected = torch.tensor([[1.0, 1.0], [1 - e(1.0), 1 - e(0.5)],
                             [1 - 0.5 * e(1.0), 1 - 0.5 * e(0.5)]])
    assert _close(keep, expected) < 1e-6, keep
    # vtn.rs a_low_quality_modality_contributes_less_in_training_and_at_test
    m = Vtn(micro)
    b = 256
    vis, tac = torch.ones(b, vision_features(micro)), torch.ones(b, tactile_features(micro))
    nv = vision_features(micro)
    with torch.no_grad():
        for sampled in (False, True):
            def share(lt):
                xx = m.fusion_input((vis, torch.full((b,), 1.0)), (tac, torch.full((b,), lt)),
                                    sampled)
                return xx[:, nv:].abs().mean().item()
            good, poor = share(1.0), share(0.0)
            assert abs(good - 1.0) < 1e-6, good
            assert 0.0 < poor < 0.64, (sampled, poor)
            xx = m.fusion_input((vis, torch.full((b,), 1.0)), (tac, torch.full((b,), 0.0)), sampled)
            assert abs(xx[:, :nv].mean().item() - 1.0) < 1e-6
        # vtn.rs every_variant_gives_its_heads
        for mod, dropout, n in [("both", True, 4), ("both", False, 2), ("vision", True, 2),
                                ("tactile", True, 2), ("tactile", False, 2)]:
            c = fitted(dict(PRESETS["micro"], modality=mod, adaptive_dropout=dropout,
                            lstm_hidden=0 if dropout else 6))
            assert validate(c) is None and len(heads(c)) == n
            out = Vtn(c).eval()(random_inputs(c, 2))
            assert len(out) == n and tuple(out["object"].shape) == (2, 5)
            assert tuple(out["hardness"].shape) == (2, 3)
        # vtn.rs the_gelsight_variant_reads_an_image_at_the_hold
        c = fitted(dict(PRESETS["micro"], tactile_source="gelsight"))
        assert validate(c) is None
        out = Vtn(c).eval()(random_inputs(c, 2))
        assert len(out) == 4 and tuple(out["tactile_quality"].shape) == (2, 3)
        assert validate(dict(c, lstm_hidden=8)) is not None
        # The judger's lambda: P(good) + 0.5 P(medium).
        j = Vtn(micro).vision_judger
        img = torch.rand(3, 3, 24, 32)
        logits, lam = j(img)
        p = torch.softmax(logits, 1)
        assert _close(lam, p[:, 0] + 0.5 * p[:, 1]) < 1e-6
        # Eval = the keep probabilities: the fusion input of an eval forward equals the
        # features times keep, computed by hand from the judgers.
        m = Vtn(micro).eval()
        x = random_inputs(micro, 3)
        f = m.features(x)
        by_hand = torch.cat([
            f["vision"] * keep_probability(f["vision_judged"][1], m.fc[0].weight[:, :nv]),
            f["tactile"] * keep_probability(f["tactile_judged"][1], m.fc[0].weight[:, nv:])], 1)
        h = by_hand
        for layer in m.fc:
            h = F.relu(layer(h))
        assert _close(m(x)["object"], m.object_head(h)) < 1e-6
        # ... and adaptive_dropout=false (no judgers) leaves the features as they are.
        c = dict(micro, adaptive_dropout=False)
        m2 = Vtn(c).eval()
        f = m2.features(x)
        h = torch.cat([f["vision"], f["tactile"]], 1)
        for layer in m2.fc:
            h = F.relu(layer(h))
        assert _close(m2(x)["hardness"], m2.hardness_head(h)) < 1e-6
        # Features are unit-norm per modality.
        assert (f["vision"].norm(dim=1) - 1).abs().max() < 1e-5
        # The LSTM baseline's feature is its final hidden state.
        c = fitted(PRESETS["lstm"])
        m3 = Vtn(c).eval()
        x3 = random_inputs(c, 2)
        outs, (_, hid) = m3.tactile_lstm(x3["tactile"].reshape(2, c["tactile_rows"], -1))
        assert _close(outs[:, -1], hid) == 0.0
    # Training: the Bernoulli mask differs between draws; lambda is detached, so the
    # recognition heads send no gradient into the judgers.
    m = Vtn(micro).train()
    x = random_inputs(micro, 4)
    out = m(x)
    F.cross_entropy(out["object"], torch.tensor([0, 1, 2, 3])).backward()
    assert all(p.grad is None or p.grad.abs().max() == 0
               for p in list(m.vision_judger.parameters()) + list(m.tactile_judger.parameters()))
    assert m.vision_branch.convs[0].weight.grad.abs().max() > 0
    with torch.no_grad():
        a, bb = m(x)["object"], m(x)["object"]
    assert _close(a, bb) > 0.0, "a fresh keep mask each training forward"
    # Frozen judgers (stage 2) keep their weights in a step; every head's loss summed.
    m = Vtn(micro).freeze(["judgers"]).train()
    before = {k: v.clone() for k, v in m.state_dict().items()}
    out = m(x)
    loss = sum(F.cross_entropy(o, torch.tensor([0, 1, 2, 0])) for o in out.values())
    loss.backward()
    torch.optim.AdamW([p for p in m.parameters() if p.requires_grad], lr=1e-2).step()
    for k, v in m.state_dict().items():
        assert ("judger" in k) == torch.equal(before[k], v), k
    for name, kw, n in DATA_PARAMS:
        got = count_params(Vtn(dict(normalise_config(PRESETS[name]), **kw)))
        assert got == n, f"{name} {kw}: {got:,} parameters, vitac {n:,}"
    # safetensors round trip, strict names.
    import tempfile
    m = Vtn(micro).eval()
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "m.safetensors")
        cfg = {"model": "vtn", **{k: (list(v) if isinstance(v, tuple) else v)
                                  for k, v in micro.items()}}
        write_safetensors(path, m.state_dict(),
                          {"vitac.model": "vtn", "vitac.config": json.dumps(cfg)})
        c2, m2, _ = model_from_export(SPEC, path)
        assert c2 == normalise_config(micro)
        x = random_inputs(c2, 2)
        with torch.no_grad():
            assert all(_close(a, b) == 0.0 for a, b in zip(m(x).values(), m2.eval()(x).values()))
        names = set(m.state_dict())
        assert "vision_judger.cnn.convs.2.bias" in names and "tactile_lstm" not in str(names)
    print("selftest ok: ports of the vtn.rs unit tests (keep probabilities, low-quality "
          "modality contributes less in training and at test, every variant's heads, the "
          "GelSight variant), judger lambda, eval = keep probabilities, detached lambda, "
          "frozen judgers, parameter counts, safetensors round trip")


SPEC = Spec(name="vtn", presets=PRESETS, default_preset="paper", normalise=normalise_config,
            validate=validate, build=Vtn, fit=fit_synthetic, inputs=random_inputs, heads=heads,
            flops=vitac_flops, describe=describe, selftest=selftest, project_params={})


if __name__ == "__main__":
    main_for(SPEC, __doc__)
