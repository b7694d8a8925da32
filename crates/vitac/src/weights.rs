//! Pretrained weights into one part of a model: `vitac train --init-weights
//! PART=FILE.safetensors` (e.g. `vision_encoder=resnet18.safetensors`).
//!
//! The file is read in PyTorch's conventions (Linear weights `[out, in]`,
//! norm `weight` / `bias`), as `vitac export` writes and torchvision's
//! `state_dict` holds. Names are taken relative to PART; torchvision's ResNet
//! names are mapped onto vitac's ResNet (`layer1.0.conv1` ->
//! `stages.0.blocks.0.conv1`, `downsample.0` / `.1` -> `downsample.conv` /
//! `.bn`), so a torchvision checkpoint saved with `safetensors.torch.save_file`
//! loads as it is; its classifier (`fc.*`) and `num_batches_tracked` are
//! reported as unused. Nothing outside PART changes.

use std::path::{Path, PathBuf};

use vitac_models::burn::store::{ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
use vitac_models::Model;

use crate::train::TrainError;

/// One `PART=FILE` request.
#[derive(Debug, Clone, PartialEq)]
pub struct PartWeights {
    /// Module path of the part, e.g. `vision_encoder`.
    pub part: String,
    pub file: PathBuf,
}

impl std::str::FromStr for PartWeights {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (part, file) = s
            .split_once('=')
            .ok_or_else(|| format!("{s:?}: expected PART=FILE.safetensors"))?;
        if !is_path(part) {
            return Err(format!(
                "{part:?}: a part is a module path of letters, digits, '_' and '.'"
            ));
        }
        Ok(PartWeights {
            part: part.to_string(),
            file: PathBuf::from(file),
        })
    }
}

/// What a load did.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightsReport {
    pub part: String,
    pub file: String,
    /// Parameters of the part set from the file.
    pub loaded: usize,
    /// Parameters of the part the file does not hold (kept as they were).
    pub missing: Vec<String>,
    /// Tensors of the file no parameter of the part took.
    pub unused: Vec<String>,
}

/// torchvision ResNet names -> vitac's (`nn::resnet`), applied in order.
const TORCHVISION_RESNET: &[(&str, &str)] = &[
    (r"^layer1\.", "stages.0.blocks."),
    (r"^layer2\.", "stages.1.blocks."),
    (r"^layer3\.", "stages.2.blocks."),
    (r"^layer4\.", "stages.3.blocks."),
    (r"\.downsample\.0\.", ".downsample.conv."),
    (r"\.downsample\.1\.", ".downsample.bn."),
];

/// Loads `w.file` into the part `w.part` of `model`.
pub fn load_part(model: Model, w: &PartWeights) -> Result<(Model, WeightsReport), TrainError> {
    let file: &Path = &w.file;
    if !file.is_file() {
        return Err(TrainError::file(file, "no such safetensors file"));
    }
    let mut store = SafetensorsStore::from_file(file)
        .with_from_adapter(PyTorchToBurnAdapter)
        .skip_enum_variants(true)
        .allow_partial(true);
    for (from, to) in TORCHVISION_RESNET {
        store = store.with_key_remapping(from, *to);
    }
    // The part checked above holds no regex or replacement syntax but '.'.
    store = store.with_key_remapping(r"^(.+)$", format!("{}.$1", w.part));
    let mut model = model;
    let result = model
        .load_from(&mut store)
        .map_err(|e| TrainError::file(file, e))?;
    let prefix = format!("{}.", w.part);
    let in_part = |p: &String| p.starts_with(&prefix);
    let loaded = result.applied.iter().filter(|p| in_part(p)).count();
    if !result.errors.is_empty() {
        return Err(TrainError::file(
            file,
            format!(
                "{} tensors do not fit: {:?}",
                result.errors.len(),
                result.errors
            ),
        ));
    }
    if loaded == 0 {
        return Err(TrainError::file(
            file,
            format!(
                "no tensor of the file fits the part {:?} (the model has no such part, or the file another layout)",
                w.part
            ),
        ));
    }
    let strip = |p: &String| p.strip_prefix(&prefix).unwrap_or(p).to_string();
    Ok((
        model,
        WeightsReport {
            part: w.part.clone(),
            file: file.display().to_string(),
            loaded,
            missing: result
                .missing
                .iter()
                .map(|(p, _)| p)
                .filter(|p| in_part(p))
                .map(strip)
                .collect(),
            unused: result.unused.iter().map(strip).collect(),
        },
    ))
}

/// Whether `part` is a module path (letters, digits, '_', '.'), so it can
/// go into a regex with its dots escaped.
fn is_path(part: &str) -> bool {
    !part.is_empty()
        && part
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '.')
}

/// Copies the weights of part `from` into part `to` of the same layout
/// (a training stage's `copy`); the model is otherwise unchanged.
pub fn copy_part(model: Model, from: &str, to: &str) -> Result<Model, TrainError> {
    let invalid = |m: String| TrainError::Invalid(format!("copy {from} > {to}: {m}"));
    if !is_path(from) || !is_path(to) {
        return Err(invalid(
            "parts are module paths of letters, digits, '_' and '.'".into(),
        ));
    }
    let pattern = format!("^{}\\.", from.replace('.', "\\."));
    let mut out = SafetensorsStore::from_bytes(None)
        .skip_enum_variants(true)
        .with_regex(&pattern);
    model
        .save_into(&mut out)
        .map_err(|e| invalid(e.to_string()))?;
    let bytes = out.get_bytes().map_err(|e| invalid(e.to_string()))?;
    let mut back = SafetensorsStore::from_bytes(Some(bytes))
        .skip_enum_variants(true)
        .allow_partial(true)
        .with_key_remapping(&pattern, format!("{to}."));
    let mut model = model;
    let result = model
        .load_from(&mut back)
        .map_err(|e| invalid(e.to_string()))?;
    if !result.errors.is_empty() {
        return Err(invalid(format!("the layouts differ: {:?}", result.errors)));
    }
    let applied = result
        .applied
        .iter()
        .filter(|p| p.starts_with(&format!("{to}.")))
        .count();
    let unfilled: Vec<&str> = result
        .missing
        .iter()
        .map(|(p, _)| p.as_str())
        .filter(|p| p.starts_with(&format!("{to}.")))
        .collect();
    if applied == 0 || !result.unused.is_empty() || !unfilled.is_empty() {
        return Err(invalid(format!(
            "{applied} tensors copied, {} without a place ({}), {} of the target left as they were ({}): no such parts, or parts of different layouts",
            result.unused.len(),
            result.unused.join(", "),
            unfilled.len(),
            unfilled.join(", ")
        )));
    }
    Ok(model)
}
