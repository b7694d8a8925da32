//! vitac-sim: a physics-grounded visual-tactile grasp simulator.
//!
//! Labels come from contact mechanics ([`contact`], [`grasp`]); every sensor
//! renders the same physical state ([`sensors`]); named presets mirror the
//! published setups ([`presets`]).

pub mod contact;
pub mod grasp;
pub mod objects;
