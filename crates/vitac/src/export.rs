//! Weights out of a run, for other tools: `vitac export RUN --safetensors FILE`.
//!
//! The file holds every parameter of the run's best checkpoint under its
//! module path (`vision_blocks.0.space.query.weight`, `frms.1.spatial_conv1.bias`,
//! ...: the field names of the model's structs, list entries by index), in
//! PyTorch's conventions: Linear weights `[out, in]` (Burn keeps `[in, out]`)
//! and norm scales / shifts named `weight` / `bias` (Burn: `gamma` / `beta`),
//! so a PyTorch module with the same field names loads it with
//! `load_state_dict`. The metadata names the model (`vitac.model`) and holds
//! its whole configuration as JSON (`vitac.config`).
//!
//! A probe (`--probe FILE`) is a second safetensors file with a batch of two
//! random inputs (one tensor per model input, named as the task names it, plus
//! `<name>.mask` for variable-length inputs) and the logits the exported model
//! gives them (`logits.<head>`), so another implementation can check that it
//! computes the same function.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use vitac_models::burn::module::Module;
use vitac_models::burn::store::{
    BurnToPyTorchAdapter, ModuleSnapshot, ModuleStore, SafetensorsStore,
};
use vitac_models::burn::tensor::Device;

use crate::bench::{random_batch, synthetic_facts};
use crate::train::{to_inputs, TrainError};

/// What an export wrote.
#[derive(Debug, Clone)]
pub struct Exported {
    pub model: String,
    pub parameters: usize,
    pub tensors: usize,
}

/// Writes the best checkpoint of `run_dir` to `out` (and a probe to `probe`).
pub fn export_safetensors(
    run_dir: &Path,
    out: &Path,
    probe: Option<&Path>,
) -> Result<Exported, TrainError> {
    let device = Device::flex();
    let (cfg, model) = crate::eval::load_best(run_dir, &device)?;
    let model = model.valid();
    let config = serde_json::to_string(&cfg.model)
        .map_err(|e| TrainError::Invalid(format!("model config: {e}")))?;
    let mut store = SafetensorsStore::from_file(out)
        .with_to_adapter(BurnToPyTorchAdapter)
        .skip_enum_variants(true)
        .overwrite(true)
        .metadata("vitac.model", cfg.model.name())
        .metadata("vitac.config", config);
    model
        .save_into(&mut store)
        .map_err(|e| TrainError::file(out, e))?;
    let parameters = model.num_params();
    if let Some(probe) = probe {
        let facts = fitted_facts(run_dir, &cfg.model.task())?;
        write_probe(&cfg.model, &model, &facts, probe, &device)?;
    }
    let count = SafetensorsStore::from_file(out)
        .get_all_tensors()
        .map(|t| t.len())
        .map_err(|e| TrainError::file(out, e))?;
    Ok(Exported {
        model: cfg.model.name().to_string(),
        parameters,
        tensors: count,
    })
}

/// The shapes the run's model was fitted to (`facts.json`); runs from before
/// that file existed get the bench's synthetic shapes, which fit every model
/// whose input widths the data does not decide.
fn fitted_facts(
    run_dir: &Path,
    task: &vitac_data::task::TaskSpec,
) -> Result<vitac_models::DataFacts, TrainError> {
    let path = crate::train::RunDir::new(run_dir).facts();
    match path.exists() {
        true => crate::train::run_dir::read_json(&path),
        false => Ok(synthetic_facts(task)),
    }
}

fn write_probe(
    cfg: &vitac_models::ModelConfig,
    model: &vitac_models::Model,
    facts: &vitac_models::DataFacts,
    path: &Path,
    device: &Device,
) -> Result<(), TrainError> {
    let task = cfg.task();
    let batch = random_batch(&task, facts, 2);
    let x = to_inputs(&batch, device)?;
    model.check_inputs(&x)?;
    let outputs = model.forward(&x);
    let mut named: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    for input in &batch.inputs {
        named.push((
            input.name.clone(),
            input.shape.clone(),
            input.values.clone(),
        ));
        if let Some(mask) = &input.mask {
            let shape = input.shape[..2].to_vec();
            named.push((format!("{}.mask", input.name), shape, mask.clone()));
        }
    }
    for (head, logits) in task.heads.iter().zip(&outputs.logits) {
        let values: Vec<f32> = logits
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| TrainError::Invalid(format!("logits: {e:?}")))?;
        named.push((
            format!("logits.{}", head.name),
            logits.dims().to_vec(),
            values,
        ));
    }
    let bytes: Vec<Vec<u8>> = named
        .iter()
        .map(|(_, _, v)| v.iter().flat_map(|f| f.to_le_bytes()).collect())
        .collect();
    let views = named
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), b)| {
            TensorView::new(Dtype::F32, shape.clone(), b)
                .map(|v| (name.clone(), v))
                .map_err(|e| TrainError::Invalid(format!("probe tensor {name}: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let meta = HashMap::from([("vitac.model".to_string(), cfg.name().to_string())]);
    safetensors::serialize_to_file(views, Some(meta), path).map_err(|e| TrainError::file(path, e))
}
