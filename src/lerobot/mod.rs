//! LeRobot datasets (codebase versions 2.0, 2.1 and 3.0), read as LeRobot writes them.
//!
//! Two phases, as for LIBERO's HDF5: `plan` reads the meta files only and fails fast on
//! any structural problem, before an output exists; `episode_rows` and the
//! `video::VideoCursor` then stream one episode at a time. Problems confined to one
//! episode (its parquet rows, its video) are reported for that episode, so the others
//! still convert.
//!
//! Layouts:
//! - v2.0 / v2.1: one parquet per episode (`data_path` template with `episode_chunk`,
//!   `episode_index`), one mp4 per episode and camera (`video_path` with `video_key`),
//!   `meta/episodes.jsonl`, `meta/tasks.jsonl`, and `meta/stats.json` (v2.0) or
//!   `meta/episodes_stats.jsonl` (v2.1).
//! - v3.0: several episodes per parquet and per mp4 (`chunk_index`, `file_index`),
//!   `meta/episodes/chunk-*/file-*.parquet` with each episode's row range
//!   (`dataset_from_index`, `dataset_to_index`) and video span
//!   (`videos/<key>/from_timestamp`), `meta/tasks.parquet`, `meta/stats.json`.

//!
//! | module | job |
//! |---|---|
//! | `version` | the dataset folder of an input (hub cache included), the closed `LeRobotVersion` |
//! | `info` | `meta/info.json` typed: fps, features and their storage, path templates |
//! | `v2`, `v3` | each version's meta files → tasks and `EpisodePlan`s |
//! | `mapping` | `--map` rules and presets → output keys and their `ChannelSource` |
//! | `rows` | an episode's parquet rows, checked against its metadata |
//! | [`table`] | parquet (arrow-rs) columns → plain typed columns |
//! | [`video`] | FFmpeg frames located by timestamp |
//!
//! The conversion to prepared files is `crate::convert::lerobot`.

mod info;
mod mapping;
mod rows;
pub mod table;
mod v2;
mod v3;
mod version;
pub mod video;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::format::KeySpec;

pub use info::{Feature, Info, Storage};
pub use mapping::{ChannelSource, MapRule, Preset, BOOKKEEPING};
pub use rows::{data_columns, episode_rows, read_data_file, DataFile, EpisodeRows, OwnedRows};
pub use version::{dataset_root, detect_version, LeRobotVersion};

#[derive(Debug, thiserror::Error)]
pub enum LeRobotError {
    #[error("{path}: {msg}")]
    File { path: PathBuf, msg: String },
    #[error("{path}: episode {episode}: {msg}")]
    Episode { path: PathBuf, episode: i64, msg: String },
    #[error("{0}")]
    Usage(String),
}

fn ferr(path: &Path, msg: impl Into<String>) -> LeRobotError {
    LeRobotError::File { path: path.to_path_buf(), msg: msg.into() }
}

#[derive(Clone, Debug)]
pub struct EpisodePlan {
    pub index: i64,
    pub length: usize,
    pub task_index: i64,
    pub tasks: Vec<String>,
    pub data_file: PathBuf,
    /// v3.0: the episode's rows are those whose `index` is in this range.
    pub rows: Option<(i64, i64)>,
    /// Per video feature: the file and the time in it of the episode's first frame.
    pub videos: BTreeMap<String, (PathBuf, f64)>,
    /// v2.1: the episode's line of `episodes_stats.jsonl`.
    pub stats: Option<Value>,
}

/// A dataset, checked, before any frame is read.
#[derive(Clone, Debug)]
pub struct Plan {
    pub root: PathBuf,
    pub version: LeRobotVersion,
    pub codebase_version: String,
    pub fps: f64,
    pub info_text: String,
    /// `meta/stats.json` (v2.0, v3.0), verbatim.
    pub stats_text: Option<String>,
    pub features: Vec<Feature>,
    /// task_index → task text.
    pub tasks: BTreeMap<i64, String>,
    pub episodes: Vec<EpisodePlan>,
    pub keys: Vec<KeySpec>,
    pub sources: Vec<ChannelSource>,
    /// Meta files read (hashed into the provenance of every output).
    pub meta_files: Vec<PathBuf>,
    pub skipped_features: Vec<String>,
}

/// What a version's meta files give, besides `info.json`.
struct Meta {
    /// task_index → task text.
    tasks: BTreeMap<i64, String>,
    episodes: Vec<EpisodePlan>,
    stats_text: Option<String>,
    /// The meta files read, `info.json` aside.
    meta_files: Vec<PathBuf>,
}

/// Reads and checks the meta files of the dataset at `root` (see `dataset_root`),
/// and maps its features to output keys with `rules` (applied in order).
/// `keep_compressed`: `image` features stay encoded (`sensor_msgs/msg/CompressedImage`).
pub fn plan(root: &Path, rules: &[MapRule], keep_compressed: bool) -> Result<Plan, LeRobotError> {
    let info = Info::read(root)?;
    let Meta { tasks, mut episodes, stats_text, meta_files: read } = match info.version {
        LeRobotVersion::V2_0 | LeRobotVersion::V2_1 => v2::read_meta(root, &info)?,
        LeRobotVersion::V3_0 => v3::read_meta(root, &info)?,
    };
    let mut meta_files = vec![info.path.clone()];
    meta_files.extend(read);
    let meta = root.join("meta");
    episodes.sort_by_key(|e| e.index);
    if let Some(w) = episodes.windows(2).find(|w| w[0].index == w[1].index) {
        return Err(ferr(&meta, format!("episode {} is listed twice", w[0].index)));
    }
    if episodes.is_empty() {
        return Err(ferr(&meta, "lists no episodes"));
    }
    let (keys, sources, skipped_features) = mapping::map_features(&info.features, rules, keep_compressed, &info.path)?;
    Ok(Plan {
        root: root.to_path_buf(),
        version: info.version,
        codebase_version: info.codebase_version,
        fps: info.fps,
        info_text: info.text,
        stats_text,
        features: info.features,
        tasks,
        episodes,
        keys,
        sources,
        meta_files,
        skipped_features,
    })
}

/// `meta/stats.json` verbatim, when the dataset has one (added to `files`).
fn stats_json(meta: &Path, files: &mut Vec<PathBuf>) -> Result<Option<String>, LeRobotError> {
    let sp = meta.join("stats.json");
    if !sp.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&sp).map_err(|e| ferr(&sp, format!("cannot read: {e}")))?;
    files.push(sp);
    Ok(Some(text))
}
