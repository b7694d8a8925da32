//! vitac-models: Burn modules of the fusion networks and their baselines,
//! no I/O. Shared blocks in [`nn`], one file per model in [`models`], the
//! one interface in [`io`] and the one registry in [`zoo`].
//!
//! Burn 0.22 picks the backend at run time from a `Device`, so every model
//! is written once; the default build has the pure-Rust `flex` CPU backend.

pub(crate) mod cpu;
pub mod device;
pub mod io;
pub mod models;
pub mod nn;
pub mod optim;
pub mod zoo;

pub use burn;
pub use io::{
    AttentionMap, Flow, InputError, Inputs, Mixing, Outputs, PlacedMaps, Readout, TokenPlace,
    Values,
};
pub use vitac_data::task;
pub use zoo::{DataFacts, Model, ModelConfig, ModelSpec, Network, TrainDefaults, ZooError, MODELS};
