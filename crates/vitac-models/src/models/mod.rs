//! One file per model.

pub mod cnn_lstm;
pub mod early_fusion;
#[cfg(test)]
pub(crate) mod fit_test;
pub mod gvt;
pub mod mult;
pub mod probe;
pub mod str_cmfnet;
pub mod timesformer;
pub mod vivit;
pub mod vtfsa;
pub mod vtn;
