//! The engine's one error type.

use std::path::{Path, PathBuf};

use crate::batch::BatchError;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Data(#[from] vitac_data::DataError),
    #[error(transparent)]
    Batch(#[from] BatchError),
    #[error(transparent)]
    Model(#[from] vitac_models::ZooError),
    #[error(transparent)]
    Input(#[from] vitac_models::InputError),
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    #[error("episode index {0} is out of range")]
    Index(usize),
    #[error("{0}")]
    Invalid(String),
}

impl TrainError {
    pub(crate) fn file(path: &Path, message: impl std::fmt::Display) -> Self {
        TrainError::File {
            path: path.to_path_buf(),
            message: message.to_string(),
        }
    }
}
