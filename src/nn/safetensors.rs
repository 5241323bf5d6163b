//! safetensors checkpoints (loadable from Python with `safetensors.numpy.load_file`): an
//! 8-byte little-endian header length, a JSON header (name → dtype, shape, byte offsets, plus
//! `__metadata__` strings), then the raw little-endian data. Tensors are written in name order,
//! so the same weights give the same bytes.

use crate::error::{Error, IoContext, Result};
use std::collections::BTreeMap;
use std::path::Path;

/// A float32 tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct F32Tensor {
    /// Shape.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

/// Writes tensors and string metadata to `path` (atomically).
pub fn save(path: &Path, tensors: &BTreeMap<String, F32Tensor>, metadata: &BTreeMap<String, String>) -> Result<()> {
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        header.insert("__metadata__".into(), serde_json::to_value(metadata).expect("strings"));
    }
    let mut off = 0usize;
    for (name, t) in tensors {
        let n = t.data.len() * 4;
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": "F32", "shape": t.shape, "data_offsets": [off, off + n]}),
        );
        off += n;
    }
    let mut h = serde_json::Value::Object(header).to_string().into_bytes();
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut bytes = Vec::with_capacity(8 + h.len() + off);
    bytes.extend_from_slice(&(h.len() as u64).to_le_bytes());
    bytes.extend_from_slice(&h);
    for t in tensors.values() {
        for v in &t.data {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    crate::data::parquet::atomic_write(path, |tmp| std::fs::write(tmp, &bytes).at(tmp))
}

/// Reads a file written by [`save`] (F32 tensors only).
pub fn load(path: &Path) -> Result<(BTreeMap<String, F32Tensor>, BTreeMap<String, String>)> {
    let bytes = std::fs::read(path).at(path)?;
    let bad = |m: &str| Error::Invalid(format!("{}: not a safetensors checkpoint: {m}", path.display()));
    if bytes.len() < 8 {
        return Err(bad("too short"));
    }
    let hl = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let hb = bytes.get(8..8 + hl).ok_or_else(|| bad("truncated header"))?;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(hb).map_err(|_| bad("header is not JSON"))?;
    let data = &bytes[8 + hl..];
    let mut tensors = BTreeMap::new();
    let mut meta = BTreeMap::new();
    for (k, v) in header {
        if k == "__metadata__" {
            meta = serde_json::from_value(v).map_err(|_| bad("bad __metadata__"))?;
            continue;
        }
        if v["dtype"] != "F32" {
            return Err(bad(&format!("tensor `{k}` has dtype {}, expected F32", v["dtype"])));
        }
        let shape: Vec<usize> = serde_json::from_value(v["shape"].clone()).map_err(|_| bad("bad shape"))?;
        let offs: [usize; 2] = serde_json::from_value(v["data_offsets"].clone()).map_err(|_| bad("bad offsets"))?;
        let raw = data.get(offs[0]..offs[1]).ok_or_else(|| bad(&format!("tensor `{k}` is truncated")))?;
        let vals: Vec<f32> = raw.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect();
        if vals.len() != shape.iter().product::<usize>() {
            return Err(bad(&format!("tensor `{k}`: {} values for shape {shape:?}", vals.len())));
        }
        tensors.insert(k, F32Tensor { shape, data: vals });
    }
    Ok((tensors, meta))
}
