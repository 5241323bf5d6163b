//! A minimal reader for `.npy` float64 matrices (NumPy format versions 1–3, little-endian,
//! C order): what `cari env replay` takes from Python users (`np.save`).

use crate::error::{Error, IoContext, Result};
use std::path::Path;

/// A row-major float64 matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct F64Matrix {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// `rows * cols` values.
    pub data: Vec<f64>,
}

/// Reads a 1-D or 2-D little-endian float64 array; 1-D gives cols = 1.
pub fn read_f64_matrix(path: &Path) -> Result<F64Matrix> {
    let bytes = std::fs::read(path).at(path)?;
    let bad = |msg: String| Error::Invalid(format!("{}: not a float64 .npy matrix: {msg}", path.display()));
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("missing the \\x93NUMPY magic".into()));
    }
    let major = bytes[6];
    let (hlen, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(bad("truncated header".into()));
            }
            (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12)
        }
        v => return Err(bad(format!("format version {v}"))),
    };
    let header = std::str::from_utf8(bytes.get(start..start + hlen).ok_or_else(|| bad("truncated header".into()))?)
        .map_err(|_| bad("header is not text".into()))?;
    let field = |key: &str| -> Option<&str> {
        let i = header.find(&format!("'{key}'"))?;
        let rest = header[i + key.len() + 2..].trim_start().strip_prefix(':')?.trim_start();
        Some(rest)
    };
    let descr = field("descr").ok_or_else(|| bad("no descr".into()))?;
    if !(descr.starts_with("'<f8'") || descr.starts_with("'float64'")) {
        return Err(bad(format!("dtype {}, expected '<f8' (float64)", descr.split(',').next().unwrap_or(""))));
    }
    if field("fortran_order").is_some_and(|s| s.starts_with("True")) {
        return Err(bad("fortran_order=True; save a C-ordered array".into()));
    }
    let shape = field("shape").ok_or_else(|| bad("no shape".into()))?;
    let inner = shape.strip_prefix('(').and_then(|s| s.split(')').next()).ok_or_else(|| bad("bad shape".into()))?;
    let dims: Vec<usize> = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| bad(format!("bad shape ({inner})"))))
        .collect::<Result<_>>()?;
    let (rows, cols) = match dims.as_slice() {
        [n] => (*n, 1),
        [n, m] => (*n, *m),
        _ => return Err(bad(format!("shape ({inner}) has rank {}, expected 1 or 2", dims.len()))),
    };
    let body = &bytes[start + hlen..];
    if body.len() != rows * cols * 8 {
        return Err(bad(format!("{} data bytes for shape ({inner}), expected {}", body.len(), rows * cols * 8)));
    }
    let data = body.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect();
    Ok(F64Matrix { rows, cols, data })
}
