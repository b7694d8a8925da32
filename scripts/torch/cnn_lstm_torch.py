#!/usr/bin/env python3
"""CNN+LSTM exactly as vitac builds it, in PyTorch: a mirror to check and time against.

Mirrors crates/vitac-models/src/models/cnn_lstm.rs, nn/sequence.rs (FrameCnn,
last_step) and burn::nn::Lstm (Burn 0.22: four gate controllers, each an input and a
hidden Linear with bias, sigmoid gates, tanh cell and output activations, no clip,
zero initial state, batch first): the same parameter names (the Rust struct fields,
which `vitac export` writes), shapes and count, the same operator sequence (each
frame's channels standardised, three 3x3 stride-2 convolutions with exact GELU, a
global average per frame, the modalities' features concatenated per step, stacked
LSTMs stepped one time step at a time as Burn does, the last real step, force
parameters concatenated, FC + ReLU + FC), the same inputs and the timing protocol of
`vitac bench`. The export / probe / bench / CLI harness is vtfsa_torch.py's.

Usage (a venv outside the repo with `pip install torch numpy`; nothing else):
  python cnn_lstm_torch.py --preset grasp-state           # layout, params, FLOPs
  python cnn_lstm_torch.py --preset micro --set shared_cnn=true --set lstm_layers=2
  python cnn_lstm_torch.py --weights RUN.safetensors --probe PROBE.safetensors
  python cnn_lstm_torch.py --preset grasp-state --bench --threads 2
  python cnn_lstm_torch.py --selftest                     # ports of the Rust unit tests
Options as vtfsa_torch.py's (--set takes dotted keys: `--set samples.modality=vision`).
gflops (counted) and gflops_vitac_formula (the port of CnnLstmConfig::flops, each
stream's CNN at its own frame size) differ by what the formula leaves out (the
per-frame standardisation, pooling, activations).

Inputs, as the Rust forward receives them (what a probe holds): on STR-CMFNet's
grasp-state samples (`samples.task = grasp-state`) `vision` and `tactile` clips [B, T,
3, H, W] in [0, 1] of the modalities present and `force` [B, P] standardised (left out
of the head's input when absent, as the Rust forward does); on GVT's slip windows
(`samples.task = slip`) `vision` / `tactile` clips [B, L, 3, H, W] with `<name>.mask`
[B, L] (1 = real frame, padding at the end); the first present modality's mask picks
the last real step.

Timing protocol: vtfsa_torch.py's (bench.rs): batch-1 inference, batch-8 training
step with AdamW(1e-4, (0.9, 0.999), eps 1e-5, wd 0.01), labels i % classes, nothing
frozen (CNN+LSTM has no parts to freeze).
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
from strcmfnet_torch import PRESETS as STR_PRESETS, count_params  # noqa: E402
from vtfsa_torch import (  # noqa: E402
    Spec, _close, check_fields, last_step, main_for, model_from_export, parse_sets,
    write_safetensors)


# ----------------------------------------------------------------------------
# Configuration: CnnLstmConfig. `samples` is the other model's config, tagged with
# `task` (serde internally tagged): grasp-state (StrCmfNetConfig) or slip (GvtConfig);
# the mirror reads its modality, force parameters, clip lengths and sizes.
# ----------------------------------------------------------------------------
def _str_samples(name):
    c = {k: (list(v) if isinstance(v, tuple) else v) for k, v in STR_PRESETS[name].items()}
    return {"task": "grasp-state", **c}


# GvtConfig::d0() (d1's fields, d0's overrides); only the clip fields matter here.
GVT_D0 = dict(
    task="slip", tactile_format="images", vision_frames=8, tactile_steps=8,
    vision_size=[80, 60], tactile_size=[80, 60], window_s=0.8, stride_s=0.1,
    reach_back=True, cnn_channels=16, taxel_hidden=0, taxel_change=False,
    conv_channels=[64, 64], conv_kernel=2, conv_padding=0, specific_layers=3,
    cross_layers=3, fusion_layers=5, heads=4, fusion_heads=4, fc_hidden=64, dropout=0.1,
    modality="both", modal_specific=True, cross_modal=True, slip_weight=3.0, lr=5e-5,
    batch_size=64, tactile_width=0, cache_frozen_features=True,
)
# CnnLstmConfig::grasp_state(): STR-CMFNet's small clips, CNN 16-32-64, one LSTM of 128.
GRASP_STATE = dict(samples=_str_samples("small"), cnn_channels=16, shared_cnn=False,
                   lstm_layers=1, hidden=128, fc_hidden=64, lr=1e-3, batch_size=8)
PRESETS = {
    "grasp-state": GRASP_STATE,
    "slip": dict(GRASP_STATE, samples=GVT_D0),
    "micro": dict(GRASP_STATE, samples=_str_samples("micro"), cnn_channels=4, hidden=16,
                  fc_hidden=8),
}
# Burn's num_params (`vitac export` of 1-epoch runs of the current layout).
PROJECT_PARAMS = {"micro": 6_523, "grasp-state": 187_779, "slip": 187_650}
VARIANT_PARAMS = [  # (preset, switches, Burn's num_params of the export)
    ("micro", dict(shared_cnn=True, lstm_layers=2), 7_123),
    ("micro", {"samples.modality": "vision", "samples.force_params": 2}, 3_931),
    ("micro", {"samples.modality": "tactile", "shared_cnn": True}, 3_923),
]


def normalise_config(c):
    c = copy.deepcopy(dict(c))
    c.pop("model", None)
    check_fields(c, GRASP_STATE, "cnn-lstm")
    s = c["samples"]
    if s.get("task") not in ("grasp-state", "slip"):
        raise ValueError(f"config: samples.task = {s.get('task')!r}, expected grasp-state or slip")
    if s.get("modality") not in ("both", "vision", "tactile"):
        raise ValueError(f"config: samples.modality = {s.get('modality')!r}")
    return c


def modality(c):
    m = c["samples"]["modality"]
    return m != "tactile", m != "vision"


def streams(c):
    v, t = modality(c)
    return int(v) + int(t)


def force_params(c):
    return c["samples"]["force_params"] if c["samples"]["task"] == "grasp-state" else 0


def classes(c):
    return 3 if c["samples"]["task"] == "grasp-state" else 2


def head_name(c):
    return "grasp_state" if c["samples"]["task"] == "grasp-state" else "slip"


def validate(c):
    s = c["samples"]
    if s["task"] == "slip" and s.get("tactile_format") == "taxels" and modality(c)[1]:
        return "CNN+LSTM pairs frames; taxel series have none (use early-fusion)"
    if min(c["cnn_channels"], c["hidden"], c["lstm_layers"], c["fc_hidden"]) == 0:
        return "cnn_channels, hidden, lstm_layers and fc_hidden must be positive"
    return None


def vitac_flops(c):
    """Port of CnnLstmConfig::flops (each stream's CNN at its own frame size)."""
    s = c["samples"]
    frames = s["frames"] if s["task"] == "grasp-state" else s["vision_frames"]
    ch = float(c["cnn_channels"])

    def cnn(size):
        px = float(size[0] * size[1])
        return 2.0 * 9.0 * (px / 4.0 * 3.0 * ch + px / 16.0 * 2.0 * ch * ch
                            + px / 64.0 * 8.0 * ch * ch)

    vision, tactile = modality(c)
    cnns = vision * cnn(s["vision_size"]) + tactile * cnn(s["tactile_size"])
    hid, f = float(c["hidden"]), float(streams(c) * 4 * c["cnn_channels"])
    lstm = 2.0 * 4.0 * hid * (f + hid) + (c["lstm_layers"] - 1.0) * 2.0 * 4.0 * hid * 2.0 * hid
    return frames * (cnns + lstm)


# ----------------------------------------------------------------------------
# Blocks: FrameCnn (nn/sequence.rs), burn::nn::Lstm
# ----------------------------------------------------------------------------
class FrameCnn(nn.Module):
    """Each frame's channels standardised (mean 0, std + 1e-3), then three 3x3 stride-2
    convolutions (c, 2c, 4c; padding 1, bias) with exact GELU; global average."""

    def __init__(self, c):
        super().__init__()
        self.convs = nn.ModuleList([nn.Conv2d(i, o, 3, stride=2, padding=1)
                                    for i, o in ((3, c), (c, 2 * c), (2 * c, 4 * c))])

    def maps(self, clip):  # [B, L, 3, H, W] -> [B*L, 4c, h, w]
        b, l, ch, h, w = clip.shape
        frames = clip.reshape(b * l, ch, h * w)
        centred = frames - frames.mean(2, keepdim=True)
        std = centred.pow(2).mean(2, keepdim=True).sqrt() + 1e-3
        x = (centred / std).reshape(b * l, ch, h, w)
        for conv in self.convs:
            x = F.gelu(conv(x))
        return x

    @staticmethod
    def pool(maps, b, l):  # -> [B, L, 4c]
        _, d, gh, gw = maps.shape
        return maps.reshape(b * l, d, gh * gw).mean(2).reshape(b, l, d)

    def forward(self, clip):
        b, l = clip.shape[:2]
        return self.pool(self.maps(clip), b, l)


class GateController(nn.Module):
    """burn::nn::GateController: input_transform(x) + hidden_transform(h), both with bias."""

    def __init__(self, d_input, d_output):
        super().__init__()
        self.input_transform = nn.Linear(d_input, d_output)
        self.hidden_transform = nn.Linear(d_output, d_output)

    def forward(self, x, h):
        return self.input_transform(x) + self.hidden_transform(h)


class BurnLstm(nn.Module):
    """burn::nn::Lstm (bias, batch first, forward direction, no clip, separate forget
    gate): per step i, f, o = sigmoid(gates), g = tanh(cell gate), c = f c + i g,
    h = o tanh(c); the state starts at zeros. -> (outputs [B, L, H], (cell, hidden))."""

    def __init__(self, d_input, d_hidden):
        super().__init__()
        self.input_gate = GateController(d_input, d_hidden)
        self.forget_gate = GateController(d_input, d_hidden)
        self.output_gate = GateController(d_input, d_hidden)
        self.cell_gate = GateController(d_input, d_hidden)
        self.d_hidden = d_hidden

    def forward(self, x, state=None):
        b, l, _ = x.shape
        if state is None:
            cell = x.new_zeros(b, self.d_hidden)
            hidden = x.new_zeros(b, self.d_hidden)
        else:
            cell, hidden = state
        outs = []
        for t in range(l):
            xt = x[:, t]
            i = torch.sigmoid(self.input_gate(xt, hidden))
            f = torch.sigmoid(self.forget_gate(xt, hidden))
            o = torch.sigmoid(self.output_gate(xt, hidden))
            g = torch.tanh(self.cell_gate(xt, hidden))
            cell = f * cell + i * g
            hidden = o * torch.tanh(cell)
            outs.append(hidden)
        return torch.stack(outs, 1), (cell, hidden)


# ----------------------------------------------------------------------------
# The model (cnn_lstm.rs CnnLstm::new / forward_inner)
# ----------------------------------------------------------------------------
class CnnLstm(nn.Module):
    def __init__(self, c):
        super().__init__()
        c = normalise_config(c)
        err = validate(c)
        if err:
            raise ValueError(f"invalid cnn-lstm configuration: {err}")
        self.c = c
        v, t = modality(c)
        self.vision_cnn = FrameCnn(c["cnn_channels"]) if v or (t and c["shared_cnn"]) else None
        self.tactile_cnn = FrameCnn(c["cnn_channels"]) if t and not c["shared_cnn"] else None
        features = streams(c) * 4 * c["cnn_channels"]
        self.lstms = nn.ModuleList([BurnLstm(features if k == 0 else c["hidden"], c["hidden"])
                                    for k in range(c["lstm_layers"])])
        self.fc1 = nn.Linear(c["hidden"] + force_params(c), c["fc_hidden"])
        self.fc2 = nn.Linear(c["fc_hidden"], classes(c))

    def steps(self, x):
        """Per-step features [B, L, F] of the present modalities, and the first mask."""
        parts, mask = [], None
        for name, present in zip(("vision", "tactile"), modality(self.c)):
            if not present:
                continue
            cnn = self.tactile_cnn if name == "tactile" and self.tactile_cnn is not None \
                else self.vision_cnn
            clip = x[name]
            b, l = clip.shape[:2]
            parts.append(FrameCnn.pool(cnn.maps(clip), b, l))
            if mask is None:
                mask = x.get(f"{name}.mask")
        return torch.cat(parts, 2), mask

    def forward(self, x):
        """x: clips (and masks, force) as the probe names them -> {head: logits}."""
        h, mask = self.steps(x)
        for lstm in self.lstms:
            h = lstm(h)[0]
        last = last_step(h, mask)
        if force_params(self.c) > 0 and x.get("force") is not None:
            last = torch.cat([last, x["force"]], 1)
        return OrderedDict([(head_name(self.c), self.fc2(F.relu(self.fc1(last))))])


def random_inputs(c, b, gen=None):
    """bench.rs random_batch: every input U(0, 1); slip clips with all-ones masks."""
    s = c["samples"]
    v, t = modality(c)
    x = {}
    if s["task"] == "grasp-state":
        for name, on in (("tactile", t), ("vision", v)):
            if on:
                w, h = s[f"{name}_size"]
                x[name] = torch.rand(b, s["frames"], 3, h, w, generator=gen)
        x["force"] = torch.rand(b, s["force_params"], generator=gen)
    else:
        for name, on, l in (("vision", v, s["vision_frames"]), ("tactile", t, s["tactile_steps"])):
            if on:
                w, h = s[f"{name}_size"]
                x[name] = torch.rand(b, l, 3, h, w, generator=gen)
                x[f"{name}.mask"] = torch.ones(b, l)
    return x


def describe(c, model):
    s = c["samples"]
    v, t = modality(c)
    length = s["frames"] if s["task"] == "grasp-state" else s["vision_frames"]
    print(f"CNN+LSTM (vitac layout) on {s['task']} samples: modality {s['modality']}, "
          f"{length} steps, camera {s['vision_size'][0]}x{s['vision_size'][1]}, tactile "
          f"{s['tactile_size'][0]}x{s['tactile_size'][1]}, force params {force_params(c)}")
    k = c["cnn_channels"]
    print(f"  FrameCnn {k}-{2 * k}-{4 * k} ({'shared' if c['shared_cnn'] else 'one per modality'})"
          f" -> {streams(c) * 4 * k} features a step; LSTM x{c['lstm_layers']} of {c['hidden']}; "
          f"head FC({c['hidden'] + force_params(c)}, {c['fc_hidden']}) ReLU FC(., {classes(c)})")


# ----------------------------------------------------------------------------
# Self-test: ports of the Rust unit tests (cnn_lstm.rs) and checks of the parts
# ----------------------------------------------------------------------------
def selftest():
    torch.manual_seed(0)
    micro = normalise_config(PRESETS["micro"])
    with torch.no_grad():
        # cnn_lstm.rs every_variant_gives_its_classes
        for shared in (False, True):
            for layers in (1, 2):
                c = dict(micro, shared_cnn=shared, lstm_layers=layers)
                assert validate(normalise_config(c)) is None
                m = CnnLstm(c).eval()
                assert (m.tactile_cnn is not None) == (not shared)
                assert tuple(m(random_inputs(normalise_config(c), 2))["grasp_state"].shape) == (2, 3)
        slip = normalise_config(PRESETS["slip"])
        assert validate(slip) is None
        assert tuple(CnnLstm(slip).eval()(random_inputs(slip, 1))["slip"].shape) == (1, 2)
        taxels = dict(slip, samples=dict(slip["samples"], tactile_format="taxels"))
        assert validate(normalise_config(taxels)) is not None
        for mod in ("vision", "tactile"):
            c = normalise_config(dict(micro, samples=dict(micro["samples"], modality=mod)))
            m = CnnLstm(c).eval()
            assert (m.vision_cnn is None) == (mod == "tactile")
            assert m.lstms[0].input_gate.input_transform.in_features == 4 * c["cnn_channels"]
            assert tuple(m(random_inputs(c, 2))["grasp_state"].shape) == (2, 3)
        # shared_cnn on tactile only: the vision CNN serves the tactile clips.
        c = normalise_config(dict(micro, shared_cnn=True,
                                  samples=dict(micro["samples"], modality="tactile")))
        m = CnnLstm(c)
        assert m.vision_cnn is not None and m.tactile_cnn is None
        # burn::nn::Lstm = torch.nn.LSTM with the same weights (torch's gate order i, f, g, o).
        lstm = BurnLstm(5, 7)
        ref = nn.LSTM(5, 7, batch_first=True)
        gates = [lstm.input_gate, lstm.forget_gate, lstm.cell_gate, lstm.output_gate]
        ref.weight_ih_l0.copy_(torch.cat([g.input_transform.weight for g in gates]))
        ref.weight_hh_l0.copy_(torch.cat([g.hidden_transform.weight for g in gates]))
        ref.bias_ih_l0.copy_(torch.cat([g.input_transform.bias for g in gates]))
        ref.bias_hh_l0.copy_(torch.cat([g.hidden_transform.bias for g in gates]))
        x = torch.randn(3, 6, 5)
        ours, (cell, hidden) = lstm(x)
        theirs, (h_n, c_n) = ref(x)
        assert _close(ours, theirs) < 1e-6 and _close(hidden, h_n[0]) < 1e-6
        assert _close(cell, c_n[0]) < 1e-6
        # FrameCnn: each frame's channels standardised, so a per-channel gain and
        # offset of a frame barely changes its features (only through the 1e-3).
        cnn = FrameCnn(4)
        clip = torch.rand(2, 3, 3, 16, 20)
        gain = torch.tensor([2.0, 0.5, 3.0]).reshape(1, 1, 3, 1, 1)
        assert _close(cnn(clip), cnn(clip * gain + 0.3)) < 1e-2
        assert tuple(cnn.maps(clip).shape) == (6, 16, 2, 3)
        # Padded slip windows: padding after the last real frame leaves the logits alone.
        c = normalise_config(dict(micro, samples=dict(
            GVT_D0, vision_size=[32, 24], tactile_size=[32, 24], vision_frames=5,
            tactile_steps=5)))
        m = CnnLstm(c).eval()
        x = random_inputs(c, 2)
        ref = m(x)["slip"]
        pad = {k: (torch.cat([v, torch.rand(2, 3, *v.shape[2:])], 1) if k in ("vision", "tactile")
                   else torch.cat([v, torch.zeros(2, 3)], 1)) for k, v in x.items()}
        assert _close(m(pad)["slip"], ref) < 1e-5
        short = {k: v[:1, :3] for k, v in x.items()}
        ragged = {k: v.clone() for k, v in x.items()}
        ragged["vision.mask"][0, 3:] = 0.0
        ragged["tactile.mask"][0, 3:] = 0.0
        assert _close(m(ragged)["slip"][:1], m(short)["slip"]) < 1e-5
        assert _close(m(ragged)["slip"][1:], ref[1:]) < 1e-6
        # The force parameters enter the head; without the input the head reads none.
        m = CnnLstm(micro).eval()
        x = random_inputs(micro, 2)
        y = dict(x, force=x["force"] + 1.0)
        assert _close(m(x)["grasp_state"], m(y)["grasp_state"]) > 1e-6
    # Every variant trains: gradients reach every parameter.
    for shared in (False, True):
        for layers in (1, 2):
            c = normalise_config(dict(micro, shared_cnn=shared, lstm_layers=layers))
            m = CnnLstm(c).train()
            F.cross_entropy(m(random_inputs(c, 4))["grasp_state"],
                            torch.tensor([0, 1, 2, 0])).backward()
            assert all(p.grad is not None for p in m.parameters())
    for name, n in PROJECT_PARAMS.items():
        got = count_params(CnnLstm(PRESETS[name]))
        assert got == n, f"{name}: {got:,} parameters, vitac {n:,}"
    for preset, kw, n in VARIANT_PARAMS:
        c = parse_sets(PRESETS[preset], [f"{k}={json.dumps(v)}" for k, v in kw.items()])
        got = count_params(CnnLstm(c))
        assert got == n, f"{preset} {kw}: {got:,} parameters, vitac {n:,}"
    # safetensors round trip, strict names.
    import tempfile
    m = CnnLstm(dict(micro, lstm_layers=2)).eval()
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "m.safetensors")
        cfg = {"model": "cnn-lstm", **m.c}
        write_safetensors(path, m.state_dict(),
                          {"vitac.model": "cnn-lstm", "vitac.config": json.dumps(cfg)})
        c2, m2, _ = model_from_export(SPEC, path)
        x = random_inputs(c2, 2)
        with torch.no_grad():
            assert _close(m(x)["grasp_state"], m2.eval()(x)["grasp_state"]) == 0.0
        assert "lstms.1.forget_gate.hidden_transform.bias" in m.state_dict()
    print("selftest ok: ports of the cnn_lstm.rs unit tests (every variant, slip task, taxels "
          "refused), Burn LSTM = torch LSTM, FrameCnn standardisation, padded windows, force "
          "input, gradients, parameter counts, safetensors round trip")


SPEC = Spec(name="cnn-lstm", presets=PRESETS, default_preset="grasp-state",
            normalise=normalise_config, validate=validate, build=CnnLstm, fit=lambda c: c,
            inputs=random_inputs, heads=lambda c: [(head_name(c), classes(c))],
            flops=vitac_flops, describe=describe, selftest=selftest,
            project_params=PROJECT_PARAMS)


if __name__ == "__main__":
    main_for(SPEC, __doc__)
