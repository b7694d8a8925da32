//! Shared building blocks. Every forward documents its shapes.

pub mod attention;
pub mod batch_norm;
pub mod conv;
pub mod cross_modal;
pub mod frm;
pub mod fused_attention;
pub mod gelu;
pub mod layer_norm;
pub mod linear;
pub mod max_pool;
pub mod mlp;
pub mod patch;
mod patchify;
pub mod resnet;
pub mod sequence;
pub mod softmax;
pub mod space_time;
pub mod streams;
