//! One file per model.

pub mod str_cmfnet;
