//! The one registry: a model name to its configuration presets and
//! constructor. A new model is a new file in `models/` plus one entry here.

use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::io::{InputError, Inputs, Outputs};
use crate::models::str_cmfnet::{StrCmfNet, StrCmfNetConfig};

/// Names accepted by `--model`.
pub const MODELS: [&str; 1] = ["str-cmfnet"];
/// Presets accepted by `--preset`.
pub const PRESETS: [&str; 3] = ["paper", "small", "micro"];

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ZooError {
    #[error("unknown model {0:?}; known models: {known}", known = MODELS.join(", "))]
    UnknownModel(String),
    #[error("unknown preset {0:?} for {1}; known presets: {known}", known = PRESETS.join(", "))]
    UnknownPreset(String, String),
    #[error("invalid {model} configuration: {message}")]
    Invalid { model: String, message: String },
}

/// A model's configuration, tagged by model name (this is what run folders store).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "kebab-case")]
pub enum ModelConfig {
    StrCmfnet(StrCmfNetConfig),
}

impl ModelConfig {
    /// The named preset of a model.
    pub fn preset(model: &str, preset: &str) -> Result<Self, ZooError> {
        match model {
            "str-cmfnet" => Ok(ModelConfig::StrCmfnet(match preset {
                "paper" => StrCmfNetConfig::paper(),
                "small" => StrCmfNetConfig::small(),
                "micro" => StrCmfNetConfig::micro(),
                other => return Err(ZooError::UnknownPreset(other.into(), model.into())),
            })),
            other => Err(ZooError::UnknownModel(other.into())),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            ModelConfig::StrCmfnet(_) => "str-cmfnet",
        }
    }

    pub fn validate(&self) -> Result<(), ZooError> {
        let r = match self {
            ModelConfig::StrCmfnet(c) => c.validate(),
        };
        r.map_err(|message| ZooError::Invalid {
            model: self.name().into(),
            message,
        })
    }

    /// Builds the model with fresh parameters.
    pub fn init(&self, device: &Device) -> Result<Model, ZooError> {
        self.validate()?;
        Ok(match self {
            ModelConfig::StrCmfnet(c) => Model::StrCmfnet(c.init(device)),
        })
    }

    /// FLOPs of one forward pass at batch 1.
    pub fn flops(&self) -> f64 {
        match self {
            ModelConfig::StrCmfnet(c) => c.flops(),
        }
    }

    /// Classes of each output head.
    pub fn classes(&self) -> Vec<usize> {
        match self {
            ModelConfig::StrCmfnet(c) => vec![c.classes],
        }
    }
}

/// Any registered model, behind the one interface.
#[derive(Module, Debug)]
pub enum Model {
    StrCmfnet(StrCmfNet),
}

impl Model {
    pub fn check_inputs(&self, x: &Inputs) -> Result<(), InputError> {
        match self {
            Model::StrCmfnet(m) => m.check_inputs(x),
        }
    }
    pub fn forward(&self, x: &Inputs) -> Outputs {
        match self {
            Model::StrCmfnet(m) => m.forward(x),
        }
    }
}
