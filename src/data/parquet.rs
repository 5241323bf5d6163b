//! The Parquet side of the transition table: schema, an atomic writer with provenance in the
//! footer, and a validating reader. Settings follow research/io.md §6: FixedSizeList vector
//! columns (Polars reads `Array(Float32, d)` thanks to the `ARROW:schema` footer), dictionary
//! encoding off for floats, zstd(3), 256 Ki-row row groups.

use super::{Domain, StateMatrix, Transitions};
use crate::error::{Error, IoContext, Result};
use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, LargeStringArray, RecordBatch,
    StringArray, StringViewArray, UInt8Array, UInt16Array, UInt32Array,
};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::arrow_writer::{ArrowColumnChunk, compute_leaves};
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::schema::types::ColumnPath;
use rayon::prelude::*;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Version of the table layout; bumped on any incompatible change and checked on read.
pub const FORMAT_VERSION: &str = "1";
/// Footer key holding the layout version.
pub const KEY_FORMAT: &str = "cari.format_version";
/// Footer key holding the provenance JSON (stage, config hash, input hashes, code version).
pub const KEY_PROVENANCE: &str = "cari.provenance";
/// Footer key of a multi-source mix: its list of dynamics (`[{id, label, dynamics}]`), which
/// the `dynamics` column indexes.
pub const KEY_DYNAMICS: &str = "cari.dynamics";
/// Rows per row group (research/io.md: 256 Ki rows).
pub const ROW_GROUP_ROWS: usize = 256 * 1024;

fn fsl(name: &str, inner: DataType, dim: usize) -> Field {
    Field::new(name, DataType::FixedSizeList(Arc::new(Field::new("item", inner, false)), dim as i32), false)
}

/// The Arrow schema of a table with these widths and optional columns.
pub fn schema_for(t: &Transitions) -> SchemaRef {
    let mut f = vec![
        fsl("observations", DataType::Float32, t.obs_dim),
        fsl("actions", DataType::Float32, t.act_dim),
        fsl("next_observations", DataType::Float32, t.obs_dim),
        Field::new("rewards", DataType::Float32, false),
        Field::new("terminals", DataType::Boolean, false),
        Field::new("timeouts", DataType::Boolean, false),
        Field::new("episode", DataType::UInt32, false),
        Field::new("step", DataType::UInt32, false),
        Field::new("domain", DataType::Utf8, false),
    ];
    if t.weight.is_some() {
        f.push(Field::new("weight", DataType::Float32, false));
    }
    if let Some(q) = &t.qpos {
        f.push(fsl("qpos", DataType::Float64, q.dim));
    }
    if let Some(q) = &t.qvel {
        f.push(fsl("qvel", DataType::Float64, q.dim));
    }
    if t.horizon.is_some() {
        f.push(Field::new("horizon", DataType::UInt8, false));
    }
    if t.dynamics.is_some() {
        f.push(Field::new("dynamics", DataType::UInt16, false));
    }
    Arc::new(Schema::new(f))
}

fn fsl_f32(field: &Field, v: &[f32], dim: usize) -> ArrayRef {
    let DataType::FixedSizeList(inner, _) = field.data_type() else { unreachable!("schema_for") };
    Arc::new(FixedSizeListArray::new(inner.clone(), dim as i32, Arc::new(Float32Array::from(v.to_vec())), None))
}

fn fsl_f64(field: &Field, v: &[f64], dim: usize) -> ArrayRef {
    let DataType::FixedSizeList(inner, _) = field.data_type() else { unreachable!("schema_for") };
    Arc::new(FixedSizeListArray::new(inner.clone(), dim as i32, Arc::new(Float64Array::from(v.to_vec())), None))
}

/// Builds the record batch for rows `a..b`.
fn batch(t: &Transitions, schema: &SchemaRef, a: usize, b: usize) -> Result<RecordBatch> {
    let (o, d) = (t.obs_dim, t.act_dim);
    let mut cols: Vec<ArrayRef> = Vec::with_capacity(schema.fields().len());
    let fields = schema.fields();
    cols.push(fsl_f32(&fields[0], &t.observations[a * o..b * o], o));
    cols.push(fsl_f32(&fields[1], &t.actions[a * d..b * d], d));
    cols.push(fsl_f32(&fields[2], &t.next_observations[a * o..b * o], o));
    cols.push(Arc::new(Float32Array::from(t.rewards[a..b].to_vec())));
    cols.push(Arc::new(BooleanArray::from(t.terminals[a..b].to_vec())));
    cols.push(Arc::new(BooleanArray::from(t.timeouts[a..b].to_vec())));
    cols.push(Arc::new(UInt32Array::from(t.episode[a..b].to_vec())));
    cols.push(Arc::new(UInt32Array::from(t.step[a..b].to_vec())));
    cols.push(Arc::new(StringArray::from_iter_values(t.domain[a..b].iter().map(|d| d.as_str()))));
    let mut k = 9;
    if let Some(w) = &t.weight {
        cols.push(Arc::new(Float32Array::from(w[a..b].to_vec())));
        k += 1;
    }
    for q in [&t.qpos, &t.qvel].into_iter().flatten() {
        cols.push(fsl_f64(&fields[k], &q.data[a * q.dim..b * q.dim], q.dim));
        k += 1;
    }
    if let Some(h) = &t.horizon {
        cols.push(Arc::new(UInt8Array::from(h[a..b].to_vec())));
    }
    if let Some(h) = &t.dynamics {
        cols.push(Arc::new(UInt16Array::from(h[a..b].to_vec())));
    }
    RecordBatch::try_new(schema.clone(), cols).map_err(|e| Error::Invalid(format!("building record batch: {e}")))
}

/// Writer settings shared by every table we write.
pub fn writer_properties(footer: &[(String, String)]) -> WriterProperties {
    let mut kv = vec![KeyValue::new(KEY_FORMAT.into(), FORMAT_VERSION.to_string())];
    kv.extend(footer.iter().map(|(k, v)| KeyValue::new(k.clone(), v.clone())));
    WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(3).expect("valid level")))
        .set_dictionary_enabled(false)
        .set_column_dictionary_enabled(ColumnPath::from("domain"), true)
        .set_max_row_group_row_count(Some(ROW_GROUP_ROWS))
        .set_created_by(format!("cari {}", env!("CARGO_PKG_VERSION")))
        .set_key_value_metadata(Some(kv))
        .build()
}

/// Temp path next to `out`, so the final rename stays on one file system.
pub fn temp_path(out: &Path) -> PathBuf {
    let name = out.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    out.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Removes temp files of dead processes next to `out` (`.NAME.tmp-PID` where PID is gone), so a
/// SIGKILLed run leaves nothing behind once the next run starts.
pub fn sweep_stale_temps(out: &Path) {
    let Some(name) = out.file_name().map(|s| s.to_string_lossy().into_owned()) else { return };
    let dir = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let prefix = format!(".{name}.tmp-");
    let Ok(rd) = std::fs::read_dir(&dir) else { return };
    for e in rd.flatten() {
        let n = e.file_name().to_string_lossy().into_owned();
        if let Some(pid) = n.strip_prefix(&prefix).and_then(|p| p.parse::<u32>().ok())
            && pid != std::process::id()
            && !Path::new(&format!("/proc/{pid}")).exists()
        {
            let p = e.path();
            let _ = if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) };
        }
    }
}

/// Runs `write(tmp)` on a temp path beside `out` and renames it into place: the parent dir is
/// created, temps of dead runs are swept first, and a failed write removes its temp. A killed
/// process leaves at most a hidden `.NAME.tmp-PID` file (swept by the next run), never a
/// partial `out`. Every file cari writes goes through here.
pub fn atomic_write(out: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    if let Some(dir) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).at(dir)?;
    }
    sweep_stale_temps(out);
    let tmp = temp_path(out);
    let res = write(&tmp).and_then(|()| std::fs::rename(&tmp, out).at(out));
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res
}

/// Writes `t` to `out` atomically (temp file, fsync, rename; see [`atomic_write`]).
pub fn write_table(t: &Transitions, out: &Path, footer: &[(String, String)]) -> Result<()> {
    t.validate(out)?;
    atomic_write(out, |tmp| {
        let file = File::create(tmp).at(tmp)?;
        let schema = schema_for(t);
        let pq = |e: parquet::errors::ParquetError| Error::Parquet { file: out.into(), msg: e.to_string() };
        // Columns of a row group are encoded in parallel (rayon), then spliced in schema order:
        // the bytes do not depend on the thread count.
        let w = ArrowWriter::try_new(file, schema.clone(), Some(writer_properties(footer))).map_err(pq)?;
        let (mut fw, factory) = w.into_serialized_writer().map_err(pq)?;
        let n = t.len();
        let mut a = 0;
        let mut rg_index = 0;
        while a < n {
            let b = (a + ROW_GROUP_ROWS).min(n);
            let rb = batch(t, &schema, a, b)?;
            let writers = factory.create_column_writers(rg_index).map_err(pq)?;
            let mut leaves = Vec::with_capacity(writers.len());
            for (f, c) in schema.fields().iter().zip(rb.columns()) {
                leaves.extend(compute_leaves(f, c).map_err(pq)?);
            }
            let chunks: Vec<ArrowColumnChunk> = writers
                .into_par_iter()
                .zip(leaves.into_par_iter())
                .map(|(mut w, leaf)| {
                    w.write(&leaf)?;
                    w.close()
                })
                .collect::<Result<_, _>>()
                .map_err(pq)?;
            let mut rg = fw.next_row_group().map_err(pq)?;
            for c in chunks {
                c.append_to_row_group(&mut rg).map_err(pq)?;
            }
            rg.close().map_err(pq)?;
            a = b;
            rg_index += 1;
        }
        let file = fw.into_inner().map_err(pq)?;
        file.sync_all().at(tmp)
    })
}

/// Writes arbitrary non-null columns atomically with our writer settings (for side tables:
/// predictions, replays, learning curves).
pub fn write_columns(out: &Path, cols: Vec<(&str, ArrayRef)>, footer: &[(String, String)]) -> Result<()> {
    let fields: Vec<Field> = cols.iter().map(|(n, a)| Field::new(*n, a.data_type().clone(), false)).collect();
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema.clone(), cols.into_iter().map(|(_, a)| a).collect())
        .map_err(|e| Error::Invalid(format!("{}: {e}", out.display())))?;
    let pq = |e: parquet::errors::ParquetError| Error::Parquet { file: out.into(), msg: e.to_string() };
    atomic_write(out, |tmp| {
        let f = File::create(tmp).at(tmp)?;
        let mut w = ArrowWriter::try_new(f, schema, Some(writer_properties(footer))).map_err(pq)?;
        w.write(&batch).map_err(pq)?;
        let f = w.into_inner().map_err(pq)?;
        f.sync_all().at(tmp)
    })
}

/// Footer key-value pairs of a Parquet file.
pub fn read_footer(path: &Path) -> Result<Vec<(String, String)>> {
    let file = File::open(path).at(path)?;
    let b = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| Error::Parquet { file: path.into(), msg: e.to_string() })?;
    Ok(b.metadata()
        .file_metadata()
        .key_value_metadata()
        .map(|kv| kv.iter().map(|k| (k.key.clone(), k.value.clone().unwrap_or_default())).collect())
        .unwrap_or_default())
}

fn need<'a>(file: &Path, b: &'a RecordBatch, name: &str, expected: &str) -> Result<&'a ArrayRef> {
    b.column_by_name(name).ok_or_else(|| Error::Schema {
        file: file.into(),
        column: name.into(),
        msg: format!("missing (expected {expected})"),
    })
}

fn schema_err(file: &Path, column: &str, msg: impl Into<String>) -> Error {
    Error::Schema { file: file.into(), column: column.into(), msg: msg.into() }
}

/// Appends the values of a FixedSizeList<Float32> column; returns its width.
fn take_fsl_f32(file: &Path, name: &str, a: &ArrayRef, out: &mut Vec<f32>) -> Result<usize> {
    let l = a
        .as_any()
        .downcast_ref::<FixedSizeListArray>()
        .ok_or_else(|| schema_err(file, name, format!("is {}, expected FixedSizeList<Float32>[dim]", a.data_type())))?;
    let v = l
        .values()
        .as_any()
        .downcast_ref::<Float32Array>()
        .ok_or_else(|| schema_err(file, name, format!("items are {}, expected Float32", l.value_type())))?;
    if l.null_count() > 0 || v.null_count() > 0 {
        return Err(schema_err(file, name, "has nulls"));
    }
    let dim = l.value_length() as usize;
    let off = l.offset() * dim;
    out.extend_from_slice(&v.values()[off..off + l.len() * dim]);
    Ok(dim)
}

fn take_fsl_f64(file: &Path, name: &str, a: &ArrayRef, out: &mut Vec<f64>) -> Result<usize> {
    let l = a
        .as_any()
        .downcast_ref::<FixedSizeListArray>()
        .ok_or_else(|| schema_err(file, name, format!("is {}, expected FixedSizeList<Float64>[dim]", a.data_type())))?;
    let v = l
        .values()
        .as_any()
        .downcast_ref::<Float64Array>()
        .ok_or_else(|| schema_err(file, name, format!("items are {}, expected Float64", l.value_type())))?;
    let dim = l.value_length() as usize;
    let off = l.offset() * dim;
    out.extend_from_slice(&v.values()[off..off + l.len() * dim]);
    Ok(dim)
}

/// Appends a non-null primitive column.
fn take_prim<A>(file: &Path, name: &str, a: &ArrayRef, out: &mut Vec<A::Native>) -> Result<()>
where
    A: arrow_array::ArrowPrimitiveType,
{
    let arr = a
        .as_any()
        .downcast_ref::<arrow_array::PrimitiveArray<A>>()
        .ok_or_else(|| schema_err(file, name, format!("is {}, expected {}", a.data_type(), A::DATA_TYPE)))?;
    if arr.null_count() > 0 {
        return Err(schema_err(file, name, "has nulls"));
    }
    out.extend_from_slice(arr.values());
    Ok(())
}

fn take_bool(file: &Path, name: &str, a: &ArrayRef, out: &mut Vec<bool>) -> Result<()> {
    let arr = a
        .as_any()
        .downcast_ref::<BooleanArray>()
        .ok_or_else(|| schema_err(file, name, format!("is {}, expected Boolean", a.data_type())))?;
    if arr.null_count() > 0 {
        return Err(schema_err(file, name, "has nulls"));
    }
    out.extend(arr.values().iter());
    Ok(())
}

fn take_domain(file: &Path, a: &ArrayRef, out: &mut Vec<Domain>) -> Result<()> {
    let parse = |s: Option<&str>| {
        s.and_then(Domain::parse)
            .ok_or_else(|| schema_err(file, "domain", format!("value {s:?}, expected \"source\" or \"target\"")))
    };
    if let Some(s) = a.as_any().downcast_ref::<StringArray>() {
        for v in s.iter() {
            out.push(parse(v)?);
        }
    } else if let Some(s) = a.as_any().downcast_ref::<LargeStringArray>() {
        for v in s.iter() {
            out.push(parse(v)?);
        }
    } else if let Some(s) = a.as_any().downcast_ref::<StringViewArray>() {
        for v in s.iter() {
            out.push(parse(v)?);
        }
    } else {
        return Err(schema_err(file, "domain", format!("is {}, expected Utf8", a.data_type())));
    }
    Ok(())
}

/// Reads a cari table (one file). Checks the schema and the format version, so files from an
/// incompatible cari (or a tool that dropped `ARROW:schema`) are rejected with a clear message.
pub fn read_table(path: &Path) -> Result<Transitions> {
    let file = File::open(path).at(path)?;
    let pq = |e: parquet::errors::ParquetError| Error::Parquet { file: path.into(), msg: e.to_string() };
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq)?;
    if let Some(kv) = builder.metadata().file_metadata().key_value_metadata()
        && let Some(v) = kv.iter().find(|k| k.key == KEY_FORMAT)
        && v.value.as_deref() != Some(FORMAT_VERSION)
    {
        return Err(schema_err(
            path,
            KEY_FORMAT,
            format!("format version {:?}, this cari reads {FORMAT_VERSION}", v.value),
        ));
    }
    let has = |n: &str| builder.schema().field_with_name(n).is_ok();
    let (hw, hq, hv, hh, hd) = (has("weight"), has("qpos"), has("qvel"), has("horizon"), has("dynamics"));
    let reader = builder.with_batch_size(65536).build().map_err(pq)?;
    let mut t = Transitions::default();
    let (mut w, mut qp, mut qv, mut hz, mut dy) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut qpd, mut qvd) = (0, 0);
    for b in reader {
        let b = b.map_err(|e| Error::Parquet { file: path.into(), msg: e.to_string() })?;
        let obs_dim = take_fsl_f32(
            path,
            "observations",
            need(path, &b, "observations", "FixedSizeList<Float32>")?,
            &mut t.observations,
        )?;
        let act_dim =
            take_fsl_f32(path, "actions", need(path, &b, "actions", "FixedSizeList<Float32>")?, &mut t.actions)?;
        let nd = take_fsl_f32(
            path,
            "next_observations",
            need(path, &b, "next_observations", "FixedSizeList<Float32>")?,
            &mut t.next_observations,
        )?;
        if nd != obs_dim {
            return Err(schema_err(path, "next_observations", format!("width {nd}, observations width {obs_dim}")));
        }
        t.obs_dim = obs_dim;
        t.act_dim = act_dim;
        take_prim::<arrow_array::types::Float32Type>(
            path,
            "rewards",
            need(path, &b, "rewards", "Float32")?,
            &mut t.rewards,
        )?;
        take_bool(path, "terminals", need(path, &b, "terminals", "Boolean")?, &mut t.terminals)?;
        take_bool(path, "timeouts", need(path, &b, "timeouts", "Boolean")?, &mut t.timeouts)?;
        take_prim::<arrow_array::types::UInt32Type>(
            path,
            "episode",
            need(path, &b, "episode", "UInt32")?,
            &mut t.episode,
        )?;
        take_prim::<arrow_array::types::UInt32Type>(path, "step", need(path, &b, "step", "UInt32")?, &mut t.step)?;
        take_domain(path, need(path, &b, "domain", "Utf8")?, &mut t.domain)?;
        if hw {
            take_prim::<arrow_array::types::Float32Type>(path, "weight", need(path, &b, "weight", "Float32")?, &mut w)?;
        }
        if hq {
            qpd = take_fsl_f64(path, "qpos", need(path, &b, "qpos", "FixedSizeList<Float64>")?, &mut qp)?;
        }
        if hv {
            qvd = take_fsl_f64(path, "qvel", need(path, &b, "qvel", "FixedSizeList<Float64>")?, &mut qv)?;
        }
        if hh {
            take_prim::<arrow_array::types::UInt8Type>(path, "horizon", need(path, &b, "horizon", "UInt8")?, &mut hz)?;
        }
        if hd {
            let col = need(path, &b, "dynamics", "UInt16")?;
            take_prim::<arrow_array::types::UInt16Type>(path, "dynamics", col, &mut dy)?;
        }
    }
    t.weight = hw.then_some(w);
    t.qpos = hq.then_some(StateMatrix { dim: qpd, data: qp });
    t.qvel = hv.then_some(StateMatrix { dim: qvd, data: qv });
    t.horizon = hh.then_some(hz);
    t.dynamics = hd.then_some(dy);
    Ok(t)
}

/// Parquet files that make up a dataset path: the file itself, or every `*.parquet` under a
/// directory (recursively, sorted, hidden/temp files skipped), like a Polars glob scan.
pub fn dataset_files(path: &Path) -> Result<Vec<PathBuf>> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    if !path.is_dir() {
        return Err(Error::io(path, std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or directory")));
    }
    let mut out = Vec::new();
    let mut stack = vec![path.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).at(&d)? {
            let p = e.at(&d)?.path();
            let name = p.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            if name.starts_with('.') || name.starts_with('_') {
                continue;
            }
            if p.is_dir() {
                stack.push(p);
            } else if name.ends_with(".parquet") {
                out.push(p);
            }
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(Error::Empty { file: path.into(), detail: ": no .parquet files in the directory".into() });
    }
    Ok(out)
}

/// Writes a robustness table (`cari evaluate --dynamics-grid`, the `robustness` stage): one row
/// per grid point, in grid order: `point`, `body` and `factor` for a one-body shift (`all` for
/// every body, `several` and NaN otherwise), the `dynamics` label and its JSON, `episodes`, the
/// point's `seed`, the return's mean and std, the normalized score and the mean episode length.
pub fn write_robustness(
    out: &Path,
    points: &[crate::envs::Dynamics],
    results: &[crate::envs::eval::EvalResult],
    episodes: usize,
    footer: &[(String, String)],
) -> Result<()> {
    use arrow_array::{Float64Array, StringArray, UInt32Array, UInt64Array};
    let n = results.len().min(points.len());
    let single: Vec<(String, f64)> = points.iter().map(|d| d.body_factor()).collect();
    let strs =
        |f: &dyn Fn(usize) -> String| -> ArrayRef { Arc::new(StringArray::from((0..n).map(f).collect::<Vec<_>>())) };
    let f64s =
        |f: &dyn Fn(usize) -> f64| -> ArrayRef { Arc::new(Float64Array::from((0..n).map(f).collect::<Vec<_>>())) };
    let cols: Vec<(&str, ArrayRef)> = vec![
        ("point", Arc::new(UInt32Array::from((0..n as u32).collect::<Vec<_>>()))),
        ("body", strs(&|i| single[i].0.clone())),
        ("factor", f64s(&|i| single[i].1)),
        ("dynamics", strs(&|i| results[i].dynamics.clone())),
        ("dynamics_json", strs(&|i| serde_json::to_string(&points[i]).unwrap_or_default())),
        ("episodes", Arc::new(UInt32Array::from(vec![episodes as u32; n]))),
        ("seed", Arc::new(UInt64Array::from((0..n).map(|i| results[i].seed).collect::<Vec<_>>()))),
        ("return_mean", f64s(&|i| results[i].return_mean)),
        ("return_std", f64s(&|i| results[i].return_std)),
        ("normalized_score", f64s(&|i| results[i].normalized_score)),
        ("length_mean", f64s(&|i| results[i].length_mean())),
    ];
    write_columns(out, cols, footer)
}

/// One row of a robustness table, as the report reads it back.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RobustnessRow {
    /// `torso`, `thigh`, `all`, `original`, or `several`.
    pub body: String,
    /// Mass factor (NaN for a shift of several bodies).
    pub factor: f64,
    /// Dynamics label.
    pub dynamics: String,
    /// D4RL normalized score of the mean return.
    pub normalized_score: f64,
}

/// Reads the rows of a table [`write_robustness`] wrote.
pub fn read_robustness(path: &Path) -> Result<Vec<RobustnessRow>> {
    use arrow_array::{Array, Float64Array, StringArray};
    let file = File::open(path).at(path)?;
    let pq = |e: parquet::errors::ParquetError| Error::Parquet { file: path.into(), msg: e.to_string() };
    let reader = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq)?.build().map_err(pq)?;
    let mut out = Vec::new();
    for b in reader {
        let b = b.map_err(|e| Error::Parquet { file: path.into(), msg: e.to_string() })?;
        let text = |n: &str| -> Result<StringArray> {
            need(path, &b, n, "Utf8")?
                .as_any()
                .downcast_ref::<StringArray>()
                .cloned()
                .ok_or_else(|| schema_err(path, n, "expected Utf8"))
        };
        let num = |n: &str| -> Result<Float64Array> {
            need(path, &b, n, "Float64")?
                .as_any()
                .downcast_ref::<Float64Array>()
                .cloned()
                .ok_or_else(|| schema_err(path, n, "expected Float64"))
        };
        let (body, dynamics, factor, score) =
            (text("body")?, text("dynamics")?, num("factor")?, num("normalized_score")?);
        for i in 0..b.num_rows() {
            out.push(RobustnessRow {
                body: body.value(i).to_string(),
                factor: factor.value(i),
                dynamics: dynamics.value(i).to_string(),
                normalized_score: score.value(i),
            });
        }
    }
    Ok(out)
}
