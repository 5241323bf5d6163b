//! Library errors. Every variant names the file (and where it applies the key and the
//! expected shape), because a user facing a bad dataset needs to know exactly what to fix.

use std::path::PathBuf;

/// Result alias for the library.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything the library can fail with; `main.rs` maps these to exit codes.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The file could not be opened or read as HDF5 (missing, truncated, not HDF5).
    #[error("{file}: cannot read as HDF5: {msg}")]
    Hdf5 { file: PathBuf, msg: String },
    /// A required key is absent.
    #[error("{file}: missing key `{key}` (expected {expected})")]
    MissingKey { file: PathBuf, key: String, expected: String },
    /// A key has the wrong rank or shape.
    #[error("{file}: key `{key}` has shape {found:?}, expected {expected}")]
    Shape { file: PathBuf, key: String, found: Vec<usize>, expected: String },
    /// A value is NaN or infinite.
    #[error("{file}: key `{key}` has a non-finite value ({value}) at row {row}")]
    NonFinite { file: PathBuf, key: String, row: usize, value: f64 },
    /// A dataset with no rows.
    #[error("{file}: empty dataset (0 rows{detail})")]
    Empty { file: PathBuf, detail: String },
    /// Two inputs that must agree (e.g. source and target obs dims) do not.
    #[error("{what}: {a} has {a_val}, but {b} has {b_val}")]
    Mismatch { what: String, a: PathBuf, a_val: String, b: PathBuf, b_val: String },
    /// A Parquet file does not have the cari schema.
    #[error("{file}: column `{column}`: {msg}")]
    Schema { file: PathBuf, column: String, msg: String },
    /// Parquet/Arrow failures (encoding, corrupt file).
    #[error("{file}: parquet: {msg}")]
    Parquet { file: PathBuf, msg: String },
    /// Config problems: unknown field, bad value, missing file.
    #[error("{file}: config: {msg}")]
    Config { file: PathBuf, msg: String },
    /// Invalid argument or value with a free-form explanation.
    #[error("{0}")]
    Invalid(String),
    /// Simulator errors (model load, unknown body).
    #[error("{0}")]
    Env(String),
    /// File-system errors with the path they concern.
    #[error("{path}: {err}")]
    Io { path: PathBuf, err: std::io::Error },
    /// Training diverged (NaN/inf loss or weights).
    #[error("non-finite value in training: {0}")]
    Diverged(String),
}

impl Error {
    /// Wraps an `io::Error` with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), err: source }
    }
    /// For a saved training state (`file`, in a stage's resume dir) that cannot be read: adds
    /// how to start the stage over instead. Shared by every resumable stage.
    pub fn unreadable_state(self, file: &std::path::Path) -> Self {
        let dir = file.parent().unwrap_or(file);
        Error::Invalid(format!(
            "{self} (a saved training state that cannot be read; remove {} to start this stage over)",
            dir.display()
        ))
    }
    /// Exit code for the CLI: 2 = bad input/config, 3 = I/O, 4 = training diverged, 1 = other.
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::Io { .. } => 3,
            Error::Diverged(_) => 4,
            Error::Env(_) | Error::Parquet { .. } => 1,
            _ => 2,
        }
    }
}

/// Adds the file path to an io::Result.
pub trait IoContext<T> {
    /// Attach `path` to the error.
    fn at(self, path: impl Into<PathBuf>) -> Result<T>;
}

impl<T> IoContext<T> for std::io::Result<T> {
    fn at(self, path: impl Into<PathBuf>) -> Result<T> {
        self.map_err(|e| Error::io(path, e))
    }
}
