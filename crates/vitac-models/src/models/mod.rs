//! One file per model.

pub mod probe;
pub mod str_cmfnet;
