//! Typed errors of the data layer. Every error names the file (or episode),
//! the field, what was expected and what was found, so a user can fix the
//! recording without reading code.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: not valid JSON for this format: {source}", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{}: field `{field}`: expected {expected}, found {found}", path.display())]
    Invalid {
        path: PathBuf,
        field: String,
        expected: String,
        found: String,
    },
    #[error("{}: unknown format version {found} (this build reads version {supported})", path.display())]
    UnknownVersion {
        path: PathBuf,
        found: u32,
        supported: u32,
    },
    #[error("episode id {id:?} is not allowed: {reason}")]
    BadId { id: String, reason: String },
    #[error("{}: {what}", path.display())]
    Corrupt { path: PathBuf, what: String },
    #[error("{}: {what}", path.display())]
    Import { path: PathBuf, what: String },
    #[error("{}: already exists; choose a new output folder", path.display())]
    Exists { path: PathBuf },
}

impl DataError {
    /// Input an importer cannot take, and why (one line).
    pub fn import(path: impl AsRef<Path>, what: impl Into<String>) -> Self {
        DataError::Import {
            path: path.as_ref().to_path_buf(),
            what: what.into(),
        }
    }

    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    pub fn invalid(
        path: impl AsRef<Path>,
        field: impl Into<String>,
        expected: impl Into<String>,
        found: impl Into<String>,
    ) -> Self {
        DataError::Invalid {
            path: path.as_ref().to_path_buf(),
            field: field.into(),
            expected: expected.into(),
            found: found.into(),
        }
    }

    pub fn corrupt(path: impl AsRef<Path>, what: impl Into<String>) -> Self {
        DataError::Corrupt {
            path: path.as_ref().to_path_buf(),
            what: what.into(),
        }
    }
}

pub type Result<T, E = DataError> = std::result::Result<T, E>;
