//! The one registry: a model name to its configuration presets and
//! constructor. A new model is a new file in `models/` that implements
//! [`ModelSpec`] for its config and [`Network`] for its module, plus one
//! line in the `registry!` list at the bottom of this file.

use std::collections::BTreeMap;

use burn::module::Module;
use burn::tensor::Device;
use serde::{de::DeserializeOwned, Deserialize, Serialize};
use vitac_data::task::TaskSpec;

use crate::io::{check_against, InputError, Inputs, Outputs};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ZooError {
    #[error("unknown model {0:?}; known models: {known}", known = MODELS.join(", "))]
    UnknownModel(String),
    #[error("unknown preset {preset:?} for {model}; its presets: {known}")]
    UnknownPreset {
        preset: String,
        model: String,
        known: String,
    },
    #[error("invalid {model} configuration: {message}")]
    Invalid { model: String, message: String },
}

/// What the engine learned about the data before building a model: the
/// per-sample shape of each input (without the batch dimension, the longest
/// length for variable ones) and the number of classes of each head.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct DataFacts {
    pub shapes: BTreeMap<String, Vec<usize>>,
    pub head_classes: Vec<usize>,
}

/// Training settings a preset recommends (its paper's): the engine's
/// defaults start from them, and command-line flags override them.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TrainDefaults {
    pub lr: Option<f64>,
    pub batch_size: Option<usize>,
    pub weight_decay: Option<f64>,
    /// Select the best checkpoint by validation macro F1 (a rare class).
    pub select_macro_f1: bool,
    /// Train with SGD at this momentum (the paper's optimiser) instead of AdamW.
    pub sgd_momentum: Option<f64>,
}

impl TrainDefaults {
    /// A preset's learning rate and batch size, the engine's other defaults.
    pub fn recipe(lr: f64, batch_size: usize) -> Self {
        TrainDefaults {
            lr: Some(lr),
            batch_size: Some(batch_size),
            ..Default::default()
        }
    }
}

/// `m` frozen (no gradients; BatchNorm, dropout off) or trainable, for
/// [`Network::with_frozen`].
pub fn frozen_if<M: Module>(m: M, frozen: bool) -> M {
    if frozen {
        m.freeze()
    } else {
        m.unfreeze()
    }
}

/// A model's configuration: its presets, its task, its constructor.
pub trait ModelSpec: Clone + PartialEq + std::fmt::Debug + Serialize + DeserializeOwned {
    type Network: Network;
    /// Named presets, the default first; each constructor's doc names its source.
    fn presets() -> Vec<(&'static str, Self)>;
    /// Checks the configuration; the message says what to change.
    fn validate(&self) -> Result<(), String>;
    /// The inputs it reads and the heads it predicts.
    fn task(&self) -> TaskSpec;
    fn init(&self, device: &Device) -> Self::Network;
    /// FLOPs of one forward pass at batch 1.
    fn flops(&self) -> f64;
    /// Takes the sizes the data decides (channels of a series, classes of an
    /// object head) before the model is built. The default takes none.
    fn fit_to_data(&mut self, _facts: &DataFacts) {}
    /// Training settings this configuration recommends (default: the engine's).
    fn train_defaults(&self) -> TrainDefaults {
        TrainDefaults::default()
    }
    /// Names of the parts a training stage can freeze (default: none).
    fn parts() -> &'static [&'static str] {
        &[]
    }
}

/// A built model.
pub trait Network {
    /// The task of the configuration it was built from.
    fn task(&self) -> TaskSpec;
    fn forward(&self, x: &Inputs) -> Outputs;
    /// The forward pass with every attention map the model can expose, placed
    /// in its inputs (for explanations; may be slower). The default: `forward`.
    fn forward_explained(&self, x: &Inputs) -> Outputs {
        self.forward(x)
    }
    /// The forward pass returning the last convolutional maps of a CNN
    /// model ([`crate::io::PlacedMaps`]), made tracked leaves for Grad-CAM.
    /// Call it on a frozen model (`Module::freeze`) on an autodiff device.
    /// The default: `forward`, no maps.
    fn forward_cam(&self, x: &Inputs) -> Outputs {
        self.forward(x)
    }
    /// Checks beyond the declared shapes (the default: none).
    fn check(&self, _x: &Inputs) -> Result<(), InputError> {
        Ok(())
    }
    /// The model with the named parts of [`ModelSpec::parts`] frozen (no
    /// gradients, so no update and no weight decay; BatchNorm on its running
    /// statistics) and every other part trainable. Names are checked first.
    fn with_frozen(self, _frozen: &[&str]) -> Self
    where
        Self: Sized,
    {
        self
    }
}

macro_rules! registry {
    ($($name:literal => $variant:ident($config:ty, $network:ty)),+ $(,)?) => {
        /// Names accepted by `--model`.
        pub const MODELS: &[&str] = &[$($name),+];

        /// A model's configuration, tagged by model name (this is what run folders store).
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
        #[serde(tag = "model")]
        pub enum ModelConfig {
            $(#[serde(rename = $name)] $variant($config)),+
        }

        /// Any registered model, behind the one interface. Variants differ in
        /// size; a run holds one model, so boxing would buy nothing.
        #[derive(Module, Debug)]
        #[allow(clippy::large_enum_variant)]
        pub enum Model {
            $($variant($network)),+
        }

        impl ModelConfig {
            /// Every preset of `model`, the default first.
            pub fn presets_of(model: &str) -> Result<Vec<(&'static str, ModelConfig)>, ZooError> {
                match model {
                    $($name => Ok(<$config as ModelSpec>::presets()
                        .into_iter()
                        .map(|(n, c)| (n, ModelConfig::$variant(c)))
                        .collect()),)+
                    other => Err(ZooError::UnknownModel(other.into())),
                }
            }
            pub fn name(&self) -> &'static str {
                match self { $(ModelConfig::$variant(_) => $name),+ }
            }
            fn validate_model(&self) -> Result<(), String> {
                match self { $(ModelConfig::$variant(c) => c.validate()),+ }
            }
            pub fn task(&self) -> TaskSpec {
                match self { $(ModelConfig::$variant(c) => c.task()),+ }
            }
            pub fn flops(&self) -> f64 {
                match self { $(ModelConfig::$variant(c) => c.flops()),+ }
            }
            pub fn fit_to_data(&mut self, facts: &DataFacts) {
                match self { $(ModelConfig::$variant(c) => c.fit_to_data(facts)),+ }
            }
            pub fn train_defaults(&self) -> TrainDefaults {
                match self { $(ModelConfig::$variant(c) => c.train_defaults()),+ }
            }
            /// Parts a training stage can freeze.
            pub fn parts(&self) -> &'static [&'static str] {
                match self { $(ModelConfig::$variant(_) => <$config as ModelSpec>::parts()),+ }
            }
            /// Builds the model with fresh parameters.
            pub fn init(&self, device: &Device) -> Result<Model, ZooError> {
                self.validate()?;
                Ok(match self { $(ModelConfig::$variant(c) => Model::$variant(c.init(device))),+ })
            }
        }

        impl Model {
            pub fn task(&self) -> TaskSpec {
                match self { $(Model::$variant(m) => m.task()),+ }
            }
            pub fn forward(&self, x: &Inputs) -> Outputs {
                match self { $(Model::$variant(m) => m.forward(x)),+ }
            }
            /// See [`Network::forward_cam`].
            pub fn forward_cam(&self, x: &Inputs) -> Outputs {
                match self { $(Model::$variant(m) => m.forward_cam(x)),+ }
            }
            /// See [`Network::forward_explained`].
            pub fn forward_explained(&self, x: &Inputs) -> Outputs {
                match self { $(Model::$variant(m) => m.forward_explained(x)),+ }
            }
            /// The model with `frozen` parts frozen and the rest trainable.
            pub fn with_frozen(self, frozen: &[String]) -> Result<Model, ZooError> {
                let known = match &self { $(Model::$variant(_) => <$config as ModelSpec>::parts()),+ };
                if let Some(bad) = frozen.iter().find(|f| !known.contains(&f.as_str())) {
                    return Err(ZooError::Invalid {
                        model: self.task_name(),
                        message: format!(
                            "no part named {bad:?} to freeze; its parts: {}",
                            if known.is_empty() { "none".to_string() } else { known.join(", ") }
                        ),
                    });
                }
                let names: Vec<&str> = frozen.iter().map(|s| s.as_str()).collect();
                Ok(match self { $(Model::$variant(m) => Model::$variant(m.with_frozen(&names))),+ })
            }
            fn task_name(&self) -> String {
                match self { $(Model::$variant(_) => $name.to_string()),+ }
            }
            /// Rejects inputs whose shapes the model was not made for.
            pub fn check_inputs(&self, x: &Inputs) -> Result<(), InputError> {
                check_against(&self.task(), x)?;
                match self { $(Model::$variant(m) => m.check(x)),+ }
            }
        }
    };
}

impl ModelConfig {
    /// The named preset of a model.
    pub fn preset(model: &str, preset: &str) -> Result<Self, ZooError> {
        let presets = Self::presets_of(model)?;
        let known = presets
            .iter()
            .map(|(n, _)| *n)
            .collect::<Vec<_>>()
            .join(", ");
        presets
            .into_iter()
            .find(|(n, _)| *n == preset)
            .map(|(_, c)| c)
            .ok_or(ZooError::UnknownPreset {
                preset: preset.into(),
                model: model.into(),
                known,
            })
    }

    /// Checks the model's fields and the task they imply.
    pub fn validate(&self) -> Result<(), ZooError> {
        self.validate_model()
            .and_then(|()| self.task().validate())
            .map_err(|message| ZooError::Invalid {
                model: self.name().into(),
                message,
            })
    }
}

use crate::models::cnn_lstm::{CnnLstm, CnnLstmConfig};
use crate::models::early_fusion::{EarlyFusion, EarlyFusionConfig};
use crate::models::gvt::{Gvt, GvtConfig};
use crate::models::mult::{Mult, MultConfig};
use crate::models::probe::{Probe, ProbeConfig};
use crate::models::str_cmfnet::{StrCmfNet, StrCmfNetConfig};
use crate::models::timesformer::{Timesformer, TimesformerConfig};
use crate::models::vivit::{Vivit, VivitConfig};
use crate::models::vtfsa::{Vtfsa, VtfsaConfig};
use crate::models::vtn::{Vtn, VtnConfig};

registry! {
    "str-cmfnet" => StrCmfnet(StrCmfNetConfig, StrCmfNet),
    "probe" => Probe(ProbeConfig, Probe),
    "gvt" => Gvt(GvtConfig, Gvt),
    "mult" => Mult(MultConfig, Mult),
    "early-fusion" => EarlyFusion(EarlyFusionConfig, EarlyFusion),
    "cnn-lstm" => CnnLstm(CnnLstmConfig, CnnLstm),
    "timesformer" => Timesformer(TimesformerConfig, Timesformer),
    "vivit" => Vivit(VivitConfig, Vivit),
    "vtfsa" => Vtfsa(VtfsaConfig, Vtfsa),
    "vtn" => Vtn(VtnConfig, Vtn),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_of_every_model_is_valid_and_round_trips() {
        for &m in MODELS {
            let presets = ModelConfig::presets_of(m).unwrap();
            assert!(!presets.is_empty(), "{m} has no presets");
            for (name, c) in presets {
                c.validate().unwrap_or_else(|e| panic!("{m} {name}: {e}"));
                assert_eq!(c.name(), m);
                let json = serde_json::to_string(&c).unwrap();
                assert_eq!(serde_json::from_str::<ModelConfig>(&json).unwrap(), c);
            }
        }
        let e = ModelConfig::preset("str-cmfnet", "huge")
            .unwrap_err()
            .to_string();
        assert!(e.contains("small, small-online, paper, micro"), "{e}");
        assert!(matches!(
            ModelConfig::preset("resnet", "small"),
            Err(ZooError::UnknownModel(_))
        ));
    }
}
