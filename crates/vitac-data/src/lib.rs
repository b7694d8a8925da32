//! vitac-data: the one currency of vitac, the grasp [`Episode`], its on-disk
//! format ([`format`]), task specs ([`task`]), validation, seeded random streams ([`rng`]) and dataset
//! splits ([`split`]). No deep-learning dependency lives here.

pub mod episode;
pub mod error;
pub mod format;
pub mod prep;
pub mod rng;
pub mod split;
pub mod task;

pub use episode::*;
pub use error::DataError;
pub use format::{Dataset, DatasetInfo, DatasetWriter, Provenance, FORMAT_VERSION};
