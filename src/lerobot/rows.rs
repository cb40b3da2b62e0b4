//! An episode's parquet rows: the data file read once for the episodes it holds, the
//! episode's rows picked out and checked against its metadata (row count, episode and
//! frame indices, finite values), cast and sliced as its keys ask.

use std::path::{Path, PathBuf};

use super::mapping::ChannelSource;
use super::table::{self, Column};
use super::{EpisodePlan, LeRobotVersion, Plan};
use crate::format::dtype::{Array, DType};

/// A parquet data file read once and shared by the episodes it holds.
pub struct DataFile {
    pub path: PathBuf,
    pub table: table::Table,
}

/// Columns a plan reads from the data files.
pub fn data_columns(plan: &Plan) -> Vec<String> {
    let mut cols: Vec<String> = vec!["episode_index".into(), "frame_index".into(), "timestamp".into()];
    match plan.version {
        // v3.0 files hold several episodes, found by their global `index`
        LeRobotVersion::V3_0 => cols.push("index".into()),
        LeRobotVersion::V2_0 | LeRobotVersion::V2_1 => {}
    }
    for s in &plan.sources {
        match s {
            ChannelSource::Column { feature, .. }
            | ChannelSource::Image { feature }
            | ChannelSource::EncodedImage { feature } => {
                if !cols.contains(feature) {
                    cols.push(feature.clone())
                }
            }
            ChannelSource::Video { .. } => {}
        }
    }
    cols
}

pub fn read_data_file(plan: &Plan, path: &Path) -> Result<DataFile, String> {
    let cols = data_columns(plan);
    let refs: Vec<&str> = cols.iter().map(String::as_str).collect();
    let table = table::read(path, Some(&refs))?;
    Ok(DataFile { path: path.to_path_buf(), table })
}

/// One key's rows of one episode.
pub enum OwnedRows {
    Array(Array),
    /// One encoded image per step.
    Encoded(Vec<Vec<u8>>),
}

/// One episode's parquet part: the rows of its column and image keys (`None` at the
/// positions of video keys), and the video query time of each frame (its `timestamp`).
pub struct EpisodeRows {
    pub arrays: Vec<Option<OwnedRows>>,
    pub timestamps: Vec<f64>,
}

fn cast_rows(
    col: &Column,
    src_dt: DType,
    width: usize,
    start: usize,
    end: usize,
    out_dt: DType,
) -> Result<Array, String> {
    let Column::Num { dtype, width: w, data } = col else {
        return Err(format!("is {}, info.json says {src_dt} ({width} values)", col.describe()));
    };
    if *dtype != src_dt || *w != width {
        return Err(format!("is {}, info.json says {src_dt} ({width} values)", col.describe()));
    }
    let es = dtype.size();
    let rows = data.len() / (es * width).max(1);
    let n = end - start;
    let mut bytes = Vec::with_capacity(rows * n * out_dt.size());
    for r in 0..rows {
        let row = &data[(r * width + start) * es..(r * width + end) * es];
        if out_dt == *dtype {
            bytes.extend_from_slice(row);
        } else {
            let vals = Array::new(*dtype, vec![n], row.to_vec()).to_f64();
            for v in vals {
                match out_dt {
                    DType::Float64 => bytes.extend_from_slice(&v.to_le_bytes()),
                    DType::Float32 => bytes.extend_from_slice(&(v as f32).to_le_bytes()),
                    other => return Err(format!("cannot cast to {other}")),
                }
            }
        }
    }
    Ok(Array::new(out_dt, vec![rows, n], bytes))
}

/// Picks an episode's rows out of its data file and checks them against the episode
/// metadata: row count = `length`, `episode_index` constant, `frame_index` = 0..n.
pub fn episode_rows(plan: &Plan, ep: &EpisodePlan, file: &DataFile) -> Result<EpisodeRows, String> {
    let t = &file.table;
    let (lo, hi) = match ep.rows {
        None => (0, t.rows),
        Some((from, to)) => {
            let idx = t.get("index")?.ints().ok_or("column `index` is not integers")?;
            let lo = idx.iter().position(|&i| i == from).ok_or_else(|| {
                format!("holds no row with index {from} (dataset_from_index of the episodes metadata)")
            })?;
            let n = (to - from) as usize;
            if lo + n > idx.len() || idx[lo..lo + n].iter().enumerate().any(|(k, &i)| i != from + k as i64) {
                return Err(format!(
                    "rows with index {from}..{to} are not contiguous in the file (episodes metadata says {} rows)",
                    n
                ));
            }
            (lo, lo + n)
        }
    };
    let n = hi - lo;
    if n != ep.length {
        return Err(format!("has {n} rows, the episodes metadata says length {}", ep.length));
    }
    let ei = t.get("episode_index")?.ints().ok_or("column `episode_index` is not integers")?;
    if let Some((k, v)) = ei[lo..hi].iter().enumerate().find(|(_, &v)| v != ep.index) {
        return Err(format!("row {k} has episode_index {v}, expected {}", ep.index));
    }
    let fi = t.get("frame_index")?.ints().ok_or("column `frame_index` is not integers")?;
    if let Some((k, v)) = fi[lo..hi].iter().enumerate().find(|(k, &v)| v != *k as i64) {
        return Err(format!("row {k} has frame_index {v}, expected {k}"));
    }
    let ts = t.get("timestamp")?.floats().ok_or("column `timestamp` is not numbers")?;
    let timestamps = ts[lo..hi].to_vec();
    let mut arrays = Vec::with_capacity(plan.keys.len());
    for (spec, src) in plan.keys.iter().zip(&plan.sources) {
        match src {
            ChannelSource::Column { feature, dtype, width, start, end } => {
                let col = t.get(feature)?;
                let sliced = slice_rows(col, lo, hi);
                let a = cast_rows(&sliced, *dtype, *width, *start, *end, spec.dtype)
                    .map_err(|m| format!("column `{feature}` {m}"))?;
                if let Some(j) = a.first_non_finite() {
                    return Err(format!("column `{feature}`: NaN or infinite value at row {}", j / (end - start)));
                }
                arrays.push(Some(OwnedRows::Array(a)));
            }
            ChannelSource::Image { feature } => {
                let Column::Bytes(b) = t.get(feature)? else {
                    return Err(format!("column `{feature}` is not an image column"));
                };
                let (h, w) = (spec.shape[0], spec.shape[1]);
                let mut data = Vec::with_capacity(n * h * w * 3);
                for (k, img) in b[lo..hi].iter().enumerate() {
                    super::video::decode_image(img, h, w, &mut data)
                        .map_err(|m| format!("column `{feature}` row {k}: {m}"))?;
                }
                arrays.push(Some(OwnedRows::Array(Array::new(DType::Uint8, vec![n, h, w, 3], data))));
            }
            ChannelSource::EncodedImage { feature } => {
                let Column::Bytes(b) = t.get(feature)? else {
                    return Err(format!("column `{feature}` is not an image column"));
                };
                // Kept as stored, but checked to decode to the declared size.
                let (h, w) = (spec.shape[0], spec.shape[1]);
                let mut scratch = Vec::with_capacity(h * w * 3);
                for (k, img) in b[lo..hi].iter().enumerate() {
                    scratch.clear();
                    super::video::decode_image(img, h, w, &mut scratch)
                        .map_err(|m| format!("column `{feature}` row {k}: {m}"))?;
                }
                arrays.push(Some(OwnedRows::Encoded(b[lo..hi].to_vec())));
            }
            ChannelSource::Video { .. } => arrays.push(None),
        }
    }
    Ok(EpisodeRows { arrays, timestamps })
}

fn slice_rows(col: &Column, lo: usize, hi: usize) -> Column {
    match col {
        Column::Num { dtype, width, data } => {
            let rb = dtype.size() * width;
            Column::Num { dtype: *dtype, width: *width, data: data[lo * rb..hi * rb].to_vec() }
        }
        Column::Str(v) => Column::Str(v[lo..hi].to_vec()),
        Column::StrList(v) => Column::StrList(v[lo..hi].to_vec()),
        Column::Bytes(v) => Column::Bytes(v[lo..hi].to_vec()),
    }
}
