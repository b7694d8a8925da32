//! One file per model.

pub mod gvt;
pub mod probe;
pub mod str_cmfnet;
