//! `vitac export`: a trained run's weights leave in PyTorch's names and
//! layouts, every parameter once, and the probe's logits are the model's.

use safetensors::SafeTensors;
use vitac::models::burn::module::Module;
use vitac::models::burn::tensor::{Device, TensorData};
use vitac::models::io::{Inputs, Values};
use vitac::models::models::str_cmfnet::StrCmfNetConfig;
use vitac::models::{Model, ModelConfig};
use vitac::sim::Preset;
use vitac::train::{self, Source, TrainConfig, TrainOptions};

fn floats(t: &safetensors::tensor::TensorView<'_>) -> Vec<f32> {
    t.data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// A 1-epoch run of `model` on `episodes` simulated episodes of `sim`, in a
/// temporary folder.
fn trained_run(sim: &str, episodes: usize, seed: u64, model: ModelConfig) -> tempfile::TempDir {
    let p = Preset::by_name(sim).unwrap();
    let src = Source::Memory {
        name: "sim".into(),
        classes: p.class_names(),
        episodes: vitac::sim::simulate(&p, episodes, seed, &|| {}),
        redraw: None,
    };
    let mut cfg = TrainConfig::new(model);
    cfg.epochs = 1;
    cfg.augment = None;
    let dir = tempfile::tempdir().unwrap();
    let opts = TrainOptions {
        quiet: true,
        ..Default::default()
    };
    train::train(&cfg, &src, dir.path(), &opts).unwrap();
    dir
}

#[test]
fn export_writes_pytorch_layouts_and_a_probe_the_model_reproduces() {
    let dir = trained_run(
        "fruit-grasp",
        16,
        5,
        ModelConfig::StrCmfnet(StrCmfNetConfig::micro()),
    );
    let (weights, probe) = (
        dir.path().join("w.safetensors"),
        dir.path().join("p.safetensors"),
    );
    let e = vitac::export::export_safetensors(dir.path(), &weights, Some(&probe)).unwrap();

    let device = Device::flex();
    let (saved, model) = vitac::eval::load_best(dir.path(), &device).unwrap();
    let Model::StrCmfnet(net) = &model else {
        panic!("not STR-CMFNet")
    };
    let bytes = std::fs::read(&weights).unwrap();
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap();
    assert_eq!(meta["vitac.model"], "str-cmfnet");
    let config: ModelConfig = serde_json::from_str(&meta["vitac.config"]).unwrap();
    assert_eq!(config, saved.model);
    let file = SafeTensors::deserialize(&bytes).unwrap();
    let elements: usize = file
        .tensors()
        .iter()
        .map(|(_, t)| t.shape().iter().product::<usize>())
        .sum();
    assert_eq!(elements, model.num_params());
    assert_eq!(e.parameters, model.num_params());

    // Linear weights are [out, in]: the head's Burn weight [in, out] transposed.
    let head = file.tensor("head.weight").unwrap();
    let [inputs, classes] = net.head.weight.val().dims();
    assert_eq!(head.shape(), &[classes, inputs]);
    let burn: Vec<f32> = net.head.weight.val().into_data().try_to_vec().unwrap();
    let torch = floats(&head);
    for i in 0..inputs {
        for o in 0..classes {
            assert_eq!(torch[o * inputs + i], burn[i * classes + o]);
        }
    }
    // LayerNorm gamma / beta are weight / bias; convolutions keep their layout.
    let gamma: Vec<f32> = net.stage_norms[0]
        .gamma
        .val()
        .into_data()
        .try_to_vec()
        .unwrap();
    assert_eq!(floats(&file.tensor("stage_norms.0.weight").unwrap()), gamma);
    let conv = net.vision_embed.as_ref().unwrap().proj.weight.val();
    assert_eq!(
        file.tensor("vision_embed.proj.weight").unwrap().shape(),
        conv.dims().as_slice()
    );

    // The probe's logits are what the exported model computes on its inputs.
    let bytes = std::fs::read(&probe).unwrap();
    let probe = SafeTensors::deserialize(&bytes).unwrap();
    let mut x = Inputs::new();
    for name in ["vision", "tactile", "force"] {
        let t = probe.tensor(name).unwrap();
        let data = TensorData::new(floats(&t), t.shape().to_vec());
        let v = match t.shape().len() {
            5 => Values::R5(vitac::models::burn::tensor::Tensor::from_data(
                data, &device,
            )),
            _ => Values::R2(vitac::models::burn::tensor::Tensor::from_data(
                data, &device,
            )),
        };
        x.insert(name, v, None);
    }
    let logits: Vec<f32> = model.valid().forward(&x).logits[0]
        .clone()
        .into_data()
        .try_to_vec()
        .unwrap();
    let stored = floats(&probe.tensor("logits.grasp_state").unwrap());
    assert_eq!(stored.len(), 2 * 3);
    for (a, b) in logits.iter().zip(&stored) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
}

/// A taxel run's probe carries the run's own taxel width (2 arrays of 4 x 4
/// taxels, 3 axes each: 96 readings a step, and MulT `small` reads their
/// changes beside them: 192), not the bench's synthetic 8, which the fitted
/// model refuses.
#[test]
fn a_taxel_runs_probe_has_the_fitted_width() {
    let dir = trained_run(
        "slip-taxel",
        10,
        2,
        ModelConfig::preset("mult", "small").unwrap(),
    );
    let (weights, probe) = (
        dir.path().join("w.safetensors"),
        dir.path().join("p.safetensors"),
    );
    vitac::export::export_safetensors(dir.path(), &weights, Some(&probe)).unwrap();
    let bytes = std::fs::read(&probe).unwrap();
    let probe = SafeTensors::deserialize(&bytes).unwrap();
    let tactile = probe.tensor("tactile").unwrap();
    assert_eq!(tactile.shape()[0], 2);
    assert_eq!(tactile.shape()[2], 2 * (2 * 16 * 3));
    assert_eq!(probe.tensor("logits.slip").unwrap().shape(), &[2, 2]);
}
