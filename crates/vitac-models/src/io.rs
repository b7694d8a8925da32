//! The one model interface: what a model reads and what it returns.

use burn::tensor::Tensor;

/// Batched inputs; a model reads the ones its config names.
#[derive(Debug, Clone, Default)]
pub struct Inputs {
    /// Camera clips `[B, T, 3, H, W]` in [0, 1].
    pub vision: Option<Tensor<5>>,
    /// Tactile image clips `[B, T, 3, H, W]` in [0, 1].
    pub tactile: Option<Tensor<5>>,
    /// Force parameters `[B, P]`, raw units (N, mm); models normalise them.
    pub force: Option<Tensor<2>>,
}

/// One attention map a model exposes for explanations.
#[derive(Debug, Clone)]
pub struct AttentionMap {
    pub name: String,
    /// `[N, heads, Lq, Lk]`.
    pub weights: Tensor<4>,
}

/// Model outputs: logits per head (`[B, classes_h]`) and optional attention maps.
#[derive(Debug, Clone)]
pub struct Outputs {
    pub logits: Vec<Tensor<2>>,
    pub attention: Vec<AttentionMap>,
}

/// Inputs that do not fit a model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    #[error("the model needs a {0} input")]
    Missing(&'static str),
    #[error("{input} input: expected {expected}, found {found}")]
    Shape {
        input: &'static str,
        expected: String,
        found: String,
    },
}
