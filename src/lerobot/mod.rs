//! LeRobot datasets (codebase versions 2.0, 2.1 and 3.0), read as LeRobot writes them.
//!
//! Two phases, as for LIBERO's HDF5: `plan` reads the meta files only and fails fast on
//! any structural problem, before an output exists; `read_episode_rows` and the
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

pub mod table;
pub mod video;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::format::dtype::{Array, DType};
use crate::format::KeySpec;
use table::Column;

/// The LeRobot codebase versions read here. A closed enum: a new version is a compile
/// error at every place that must handle it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LeRobotVersion {
    V2_0,
    V2_1,
    V3_0,
}

impl LeRobotVersion {
    /// From info.json's `codebase_version`. A later minor version of a known major is
    /// read as the newest known minor (LeRobot keeps minors compatible; unknown keys are
    /// ignored); another major version is refused.
    pub fn parse(s: &str) -> Result<LeRobotVersion, String> {
        let t = s.trim().trim_start_matches('v');
        let mut it = t.split('.');
        let major: Option<u32> = it.next().and_then(|m| m.parse().ok());
        let minor: u32 = it.next().and_then(|m| m.parse().ok()).unwrap_or(0);
        match (major, minor) {
            (Some(2), 0) => Ok(LeRobotVersion::V2_0),
            (Some(2), _) => Ok(LeRobotVersion::V2_1),
            (Some(3), _) => Ok(LeRobotVersion::V3_0),
            _ => Err(format!(
                "codebase_version `{s}` is not supported (this tool reads LeRobot v2.0, v2.1 and v3.0); \
                 hint: convert the dataset with LeRobot's own conversion script first"
            )),
        }
    }

    /// Whether per-episode statistics are in `meta/episodes_stats.jsonl` (v2.1; v2.0 has
    /// only `meta/stats.json`, v3.0 keeps them as `stats/*` columns of the episodes files).
    pub fn episodes_stats_jsonl(self) -> bool {
        match self {
            LeRobotVersion::V2_1 => true,
            LeRobotVersion::V2_0 | LeRobotVersion::V3_0 => false,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            LeRobotVersion::V2_0 => "v2.0",
            LeRobotVersion::V2_1 => "v2.1",
            LeRobotVersion::V3_0 => "v3.0",
        }
    }
}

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

/// Columns LeRobot adds to every frame: they place frames, they are not data.
pub const BOOKKEEPING: &[&str] = &["timestamp", "frame_index", "episode_index", "index", "task_index"];

/// How a feature is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Storage {
    /// `dtype: video`: an mp4 per episode (v2) or per file (v3).
    Video,
    /// `dtype: image`: encoded image bytes in the parquet (`{bytes, path}`).
    Image,
    /// A numeric column (scalar or list).
    Numeric(DType),
    /// Strings and other types the format does not carry: left out, listed in the metadata.
    Skipped,
}

#[derive(Clone, Debug)]
pub struct Feature {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<usize>,
    pub storage: Storage,
}

impl Feature {
    fn width(&self) -> usize {
        self.shape.iter().product::<usize>().max(1)
    }
}

/// One mapping rule (`--map TARGET=SOURCE[START:END][:f64]`).
#[derive(Clone, Debug, PartialEq)]
pub struct MapRule {
    pub target: String,
    /// Candidate source features: the first one present is used (presets list the
    /// names different LeRobot exports use).
    pub sources: Vec<String>,
    pub range: Option<(usize, usize)>,
    pub cast: Option<DType>,
}

impl MapRule {
    pub fn parse(s: &str) -> Result<MapRule, String> {
        let (target, rest) = s.split_once('=').ok_or_else(|| {
            format!(
                "`{s}`: expected TARGET=SOURCE[START:END][:f64], e.g. obs/gripper_states=observation.state[6:8]:f64"
            )
        })?;
        let (rest, cast) = match rest.rsplit_once(':') {
            Some((r, c)) if !c.contains(']') => {
                let d = match c {
                    "f64" | "float64" => DType::Float64,
                    "f32" | "float32" => DType::Float32,
                    _ => return Err(format!("`{s}`: unknown cast `{c}` (use f32 or f64)")),
                };
                (r, Some(d))
            }
            _ => (rest, None),
        };
        let (source, range) = match rest.split_once('[') {
            Some((src, r)) => {
                let r = r.strip_suffix(']').ok_or_else(|| format!("`{s}`: unclosed `[`"))?;
                let (a, b) = r.split_once(':').ok_or_else(|| format!("`{s}`: a range is [START:END]"))?;
                let a: usize = a.trim().parse().map_err(|_| format!("`{s}`: bad range start `{a}`"))?;
                let b: usize = b.trim().parse().map_err(|_| format!("`{s}`: bad range end `{b}`"))?;
                if b <= a {
                    return Err(format!("`{s}`: empty range {a}:{b}"));
                }
                (src, Some((a, b)))
            }
            None => (rest, None),
        };
        if target.is_empty() || source.is_empty() {
            return Err(format!("`{s}`: empty target or source"));
        }
        let sources = source.split('|').map(str::to_string).collect();
        Ok(MapRule { target: target.to_string(), sources, range, cast })
    }
}

/// Named mapping presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// LIBERO exported to LeRobot (physical-intelligence/libero v2.0, HuggingFaceVLA/libero
    /// v3.0): 8-d state = end-effector position (3) + axis-angle (3) + gripper fingers (2),
    /// into the keys and dtypes of LIBERO's own HDF5.
    Libero,
}

impl Preset {
    pub fn rules(self) -> Vec<MapRule> {
        let r = |s: &str| MapRule::parse(s).expect("preset rules parse");
        match self {
            Preset::Libero => vec![
                r("obs/agentview_rgb=observation.images.image|image"),
                r("obs/eye_in_hand_rgb=observation.images.wrist_image|observation.images.image2|wrist_image"),
                r("obs/ee_states=observation.state|state[0:6]:f64"),
                r("obs/gripper_states=observation.state|state[6:8]:f64"),
                r("actions=action|actions:f64"),
            ],
        }
    }
}

/// Where an output key's rows come from.
#[derive(Clone, Debug, PartialEq)]
pub enum ChannelSource {
    /// Elements `start..end` of each row of a numeric column, cast to `KeySpec::dtype`.
    Column {
        feature: String,
        dtype: DType,
        width: usize,
        start: usize,
        end: usize,
    },
    Video {
        feature: String,
    },
    /// An `image` feature decoded to rgb8.
    Image {
        feature: String,
    },
    /// An `image` feature kept as the encoded bytes stored (`--keep-compressed`).
    EncodedImage {
        feature: String,
    },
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

/// The dataset folder of an input: the folder itself when it holds `meta/info.json`; for
/// a Hugging Face hub cache folder (`datasets--org--name`), the snapshot `refs/main`
/// names (or the only snapshot). `None` when it is neither.
pub fn dataset_root(dir: &Path) -> Option<PathBuf> {
    if dir.join("meta").join("info.json").is_file() {
        return Some(dir.to_path_buf());
    }
    let snaps = dir.join("snapshots");
    if !snaps.is_dir() {
        return None;
    }
    if let Ok(r) = std::fs::read_to_string(dir.join("refs").join("main")) {
        let s = snaps.join(r.trim());
        if s.join("meta").join("info.json").is_file() {
            return Some(s);
        }
    }
    let mut found: Vec<PathBuf> = std::fs::read_dir(&snaps)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("meta").join("info.json").is_file())
        .collect();
    found.sort();
    if found.len() == 1 {
        found.pop()
    } else {
        None
    }
}

/// The codebase version of a dataset folder.
pub fn detect_version(root: &Path) -> Result<LeRobotVersion, LeRobotError> {
    let p = root.join("meta").join("info.json");
    let text = std::fs::read_to_string(&p).map_err(|e| ferr(&p, format!("cannot read: {e}")))?;
    let info: Value = serde_json::from_str(&text).map_err(|e| ferr(&p, format!("not JSON: {e}")))?;
    let v = info
        .get("codebase_version")
        .and_then(Value::as_str)
        .ok_or_else(|| ferr(&p, "has no string `codebase_version`"))?;
    LeRobotVersion::parse(v).map_err(|m| ferr(&p, m))
}

/// Formats a LeRobot path template (`data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`).
fn fill_template(t: &str, vars: &[(&str, Var)]) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = t;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..].find('}').ok_or_else(|| format!("template `{t}`: unclosed `{{`"))? + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let v = vars
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v)
            .ok_or_else(|| format!("template `{t}`: unknown field `{name}`"))?;
        match v {
            Var::Int(i) => {
                let width: usize = spec.trim_start_matches('0').trim_end_matches('d').parse().unwrap_or(0);
                out.push_str(&format!("{i:0width$}"));
            }
            Var::Str(s) => out.push_str(s),
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

enum Var {
    Int(i64),
    Str(String),
}

fn read_jsonl(path: &Path) -> Result<Vec<Value>, LeRobotError> {
    let text = std::fs::read_to_string(path).map_err(|e| ferr(path, format!("cannot read: {e}")))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| ferr(path, format!("line {}: not JSON: {e}", i + 1))))
        .collect()
}

fn int_field(v: &Value, key: &str, path: &Path, what: &str) -> Result<i64, LeRobotError> {
    v.get(key).and_then(Value::as_i64).ok_or_else(|| ferr(path, format!("{what}: has no integer `{key}`")))
}

fn parse_features(info: &Value, path: &Path) -> Result<Vec<Feature>, LeRobotError> {
    let map = info.get("features").and_then(Value::as_object).ok_or_else(|| ferr(path, "has no object `features`"))?;
    let mut out = Vec::with_capacity(map.len());
    for (name, f) in map {
        let dtype = f
            .get("dtype")
            .and_then(Value::as_str)
            .ok_or_else(|| ferr(path, format!("features.{name}: has no string `dtype`")))?
            .to_string();
        let shape: Vec<usize> = f
            .get("shape")
            .and_then(Value::as_array)
            .ok_or_else(|| ferr(path, format!("features.{name}: has no list `shape`")))?
            .iter()
            .map(|d| d.as_u64().map(|d| d as usize))
            .collect::<Option<_>>()
            .ok_or_else(|| ferr(path, format!("features.{name}: `shape` is not a list of sizes")))?;
        let storage = match dtype.as_str() {
            "video" => Storage::Video,
            "image" => Storage::Image,
            "bool" => Storage::Numeric(DType::Uint8),
            d => match DType::from_name(d) {
                Some(dt) => Storage::Numeric(dt),
                None => Storage::Skipped,
            },
        };
        if matches!(storage, Storage::Video | Storage::Image) {
            let ok = shape.len() == 3 && (shape[2] == 3 || shape[0] == 3);
            if !ok {
                return Err(ferr(path, format!("features.{name}: image shape {shape:?} is not (H, W, 3)")));
            }
        }
        out.push(Feature { name: name.clone(), dtype, shape, storage });
    }
    Ok(out)
}

/// (height, width) of an image feature; LeRobot writes (H, W, C), some older exports (C, H, W).
fn image_hw(f: &Feature) -> (usize, usize) {
    if f.shape[2] == 3 {
        (f.shape[0], f.shape[1])
    } else {
        (f.shape[1], f.shape[2])
    }
}

/// Reads and checks the meta files of the dataset at `root` (see `dataset_root`),
/// and maps its features to output keys with `rules` (applied in order).
/// `keep_compressed`: `image` features stay encoded (`sensor_msgs/msg/CompressedImage`).
pub fn plan(root: &Path, rules: &[MapRule], keep_compressed: bool) -> Result<Plan, LeRobotError> {
    let meta = root.join("meta");
    let info_path = meta.join("info.json");
    let version = detect_version(root)?;
    let info_text = std::fs::read_to_string(&info_path).map_err(|e| ferr(&info_path, format!("cannot read: {e}")))?;
    let info: Value = serde_json::from_str(&info_text).map_err(|e| ferr(&info_path, format!("not JSON: {e}")))?;
    let codebase_version = info.get("codebase_version").and_then(Value::as_str).unwrap_or_default().to_string();
    let fps = info
        .get("fps")
        .and_then(Value::as_f64)
        .filter(|f| *f > 0.0 && f.is_finite())
        .ok_or_else(|| ferr(&info_path, "has no positive number `fps`"))?;
    let features = parse_features(&info, &info_path)?;
    let tmpl = |key: &str| -> Result<Option<String>, LeRobotError> {
        match info.get(key) {
            None | Some(Value::Null) => Ok(None),
            Some(Value::String(s)) => Ok(Some(s.clone())),
            Some(_) => Err(ferr(&info_path, format!("`{key}` is not a string"))),
        }
    };
    let data_path = tmpl("data_path")?.ok_or_else(|| ferr(&info_path, "has no string `data_path`"))?;
    let video_path = tmpl("video_path")?;
    let video_keys: Vec<String> =
        features.iter().filter(|f| f.storage == Storage::Video).map(|f| f.name.clone()).collect();
    if !video_keys.is_empty() && video_path.is_none() {
        return Err(ferr(&info_path, "has video features but no `video_path`"));
    }
    let chunks_size = info.get("chunks_size").and_then(Value::as_i64).unwrap_or(1000).max(1);
    let mut meta_files = vec![info_path.clone()];
    let mut stats_text = None;
    let tasks: BTreeMap<i64, String>;
    let mut episodes = Vec::new();
    match version {
        LeRobotVersion::V2_0 | LeRobotVersion::V2_1 => {
            let tp = meta.join("tasks.jsonl");
            let mut t = BTreeMap::new();
            for v in read_jsonl(&tp)? {
                let i = int_field(&v, "task_index", &tp, "a line")?;
                let s =
                    v.get("task").and_then(Value::as_str).ok_or_else(|| ferr(&tp, "a line has no string `task`"))?;
                t.insert(i, s.to_string());
            }
            meta_files.push(tp.clone());
            tasks = t;
            let by_text: BTreeMap<&str, i64> = tasks.iter().map(|(i, s)| (s.as_str(), *i)).collect();
            let mut stats: BTreeMap<i64, Value> = BTreeMap::new();
            if version.episodes_stats_jsonl() {
                let sp = meta.join("episodes_stats.jsonl");
                if sp.is_file() {
                    for v in read_jsonl(&sp)? {
                        let i = int_field(&v, "episode_index", &sp, "a line")?;
                        stats.insert(i, v.get("stats").cloned().unwrap_or(Value::Null));
                    }
                    meta_files.push(sp);
                }
            }
            let sp = meta.join("stats.json");
            if sp.is_file() {
                stats_text = Some(std::fs::read_to_string(&sp).map_err(|e| ferr(&sp, format!("cannot read: {e}")))?);
                meta_files.push(sp);
            }
            let ep = meta.join("episodes.jsonl");
            for v in read_jsonl(&ep)? {
                let index = int_field(&v, "episode_index", &ep, "a line")?;
                let what = format!("episode {index}");
                let length = int_field(&v, "length", &ep, &what)?;
                let ep_tasks: Vec<String> = v
                    .get("tasks")
                    .and_then(Value::as_array)
                    .ok_or_else(|| ferr(&ep, format!("{what}: has no list `tasks`")))?
                    .iter()
                    .filter_map(|t| t.as_str().map(str::to_string))
                    .collect();
                let first = ep_tasks.first().ok_or_else(|| ferr(&ep, format!("{what}: lists no task")))?;
                let task_index = *by_text
                    .get(first.as_str())
                    .ok_or_else(|| ferr(&ep, format!("{what}: task `{first}` is not in tasks.jsonl")))?;
                let chunk = index / chunks_size;
                let data = fill_template(
                    &data_path,
                    &[("episode_chunk", Var::Int(chunk)), ("episode_index", Var::Int(index))],
                )
                .map_err(|m| ferr(&info_path, m))?;
                let mut videos = BTreeMap::new();
                for k in &video_keys {
                    let vp = fill_template(
                        video_path.as_deref().unwrap_or_default(),
                        &[
                            ("episode_chunk", Var::Int(chunk)),
                            ("episode_index", Var::Int(index)),
                            ("video_key", Var::Str(k.clone())),
                        ],
                    )
                    .map_err(|m| ferr(&info_path, m))?;
                    videos.insert(k.clone(), (root.join(vp), 0.0));
                }
                episodes.push(EpisodePlan {
                    index,
                    length: length.max(0) as usize,
                    task_index,
                    tasks: ep_tasks,
                    data_file: root.join(data),
                    rows: None,
                    videos,
                    stats: stats.get(&index).cloned(),
                });
            }
            meta_files.push(ep);
        }
        LeRobotVersion::V3_0 => {
            let tp = meta.join("tasks.parquet");
            let cols = table::column_names(&tp).map_err(|m| ferr(&tp, m))?;
            let text_col = ["task", "__index_level_0__"]
                .into_iter()
                .find(|c| cols.iter().any(|x| x == c))
                .map(str::to_string)
                .or_else(|| {
                    let others: Vec<&String> = cols.iter().filter(|c| *c != "task_index").collect();
                    (others.len() == 1).then(|| others[0].clone())
                })
                .ok_or_else(|| ferr(&tp, "has no task text column (`task` or the pandas index)"))?;
            let t = table::read(&tp, Some(&["task_index", text_col.as_str()])).map_err(|m| ferr(&tp, m))?;
            let idx = t
                .get("task_index")
                .ok()
                .and_then(Column::ints)
                .ok_or_else(|| ferr(&tp, "`task_index` is not an integer column"))?;
            let Ok(Column::Str(texts)) = t.get(&text_col) else {
                return Err(ferr(&tp, format!("column `{text_col}` is not a string column")));
            };
            tasks = idx.into_iter().zip(texts.iter().cloned()).collect();
            meta_files.push(tp);
            let by_text: BTreeMap<&str, i64> = tasks.iter().map(|(i, s)| (s.as_str(), *i)).collect();
            let sp = meta.join("stats.json");
            if sp.is_file() {
                stats_text = Some(std::fs::read_to_string(&sp).map_err(|e| ferr(&sp, format!("cannot read: {e}")))?);
                meta_files.push(sp);
            }
            let mut files = Vec::new();
            collect_parquet(&meta.join("episodes"), &mut files).map_err(|e| ferr(&meta.join("episodes"), e))?;
            if files.is_empty() {
                return Err(ferr(&meta.join("episodes"), "holds no episodes parquet file"));
            }
            for f in files {
                let names = table::column_names(&f).map_err(|m| ferr(&f, m))?;
                let mut want: Vec<String> = [
                    "episode_index",
                    "tasks",
                    "length",
                    "data/chunk_index",
                    "data/file_index",
                    "dataset_from_index",
                    "dataset_to_index",
                ]
                .into_iter()
                .map(str::to_string)
                .collect();
                for k in &video_keys {
                    for c in ["chunk_index", "file_index", "from_timestamp"] {
                        want.push(format!("videos/{k}/{c}"));
                    }
                }
                if let Some(miss) = want.iter().find(|w| !names.contains(w)) {
                    return Err(ferr(&f, format!("has no column `{miss}`")));
                }
                let refs: Vec<&str> = want.iter().map(String::as_str).collect();
                let t = table::read(&f, Some(&refs)).map_err(|m| ferr(&f, m))?;
                let ints = |c: &str| -> Result<Vec<i64>, LeRobotError> {
                    t.get(c)
                        .ok()
                        .and_then(Column::ints)
                        .ok_or_else(|| ferr(&f, format!("column `{c}` is not integers")))
                };
                let (ei, len, dc, dfi, from, to) = (
                    ints("episode_index")?,
                    ints("length")?,
                    ints("data/chunk_index")?,
                    ints("data/file_index")?,
                    ints("dataset_from_index")?,
                    ints("dataset_to_index")?,
                );
                let Ok(Column::StrList(ep_tasks)) = t.get("tasks") else {
                    return Err(ferr(&f, "column `tasks` is not a list of strings"));
                };
                let mut vids = Vec::new();
                for k in &video_keys {
                    let c = ints(&format!("videos/{k}/chunk_index"))?;
                    let fi = ints(&format!("videos/{k}/file_index"))?;
                    let col = format!("videos/{k}/from_timestamp");
                    let ts = t
                        .get(&col)
                        .ok()
                        .and_then(Column::floats)
                        .ok_or_else(|| ferr(&f, format!("column `{col}` is not numbers")))?;
                    vids.push((k, c, fi, ts));
                }
                for r in 0..t.rows {
                    let index = ei[r];
                    let what = format!("episode {index}");
                    let first = ep_tasks[r].first().ok_or_else(|| ferr(&f, format!("{what}: lists no task")))?;
                    let task_index = *by_text
                        .get(first.as_str())
                        .ok_or_else(|| ferr(&f, format!("{what}: task `{first}` is not in tasks.parquet")))?;
                    if to[r] - from[r] != len[r] {
                        return Err(ferr(
                            &f,
                            format!(
                                "{what}: dataset_from_index..dataset_to_index ({}..{}) disagrees with length {}",
                                from[r], to[r], len[r]
                            ),
                        ));
                    }
                    let data = fill_template(
                        &data_path,
                        &[("chunk_index", Var::Int(dc[r])), ("file_index", Var::Int(dfi[r]))],
                    )
                    .map_err(|m| ferr(&info_path, m))?;
                    let mut videos = BTreeMap::new();
                    for (k, c, fi, ts) in &vids {
                        let vp = fill_template(
                            video_path.as_deref().unwrap_or_default(),
                            &[
                                ("video_key", Var::Str((*k).clone())),
                                ("chunk_index", Var::Int(c[r])),
                                ("file_index", Var::Int(fi[r])),
                            ],
                        )
                        .map_err(|m| ferr(&info_path, m))?;
                        videos.insert((*k).clone(), (root.join(vp), ts[r]));
                    }
                    episodes.push(EpisodePlan {
                        index,
                        length: len[r].max(0) as usize,
                        task_index,
                        tasks: ep_tasks[r].clone(),
                        data_file: root.join(data),
                        rows: Some((from[r], to[r])),
                        videos,
                        stats: None,
                    });
                }
                meta_files.push(f);
            }
        }
    }
    episodes.sort_by_key(|e| e.index);
    if let Some(w) = episodes.windows(2).find(|w| w[0].index == w[1].index) {
        return Err(ferr(&meta, format!("episode {} is listed twice", w[0].index)));
    }
    if episodes.is_empty() {
        return Err(ferr(&meta, "lists no episodes"));
    }
    let (keys, sources, skipped_features) = map_features(&features, rules, keep_compressed, &info_path)?;
    Ok(Plan {
        root: root.to_path_buf(),
        version,
        codebase_version,
        fps,
        info_text,
        stats_text,
        features,
        tasks,
        episodes,
        keys,
        sources,
        meta_files,
        skipped_features,
    })
}

fn collect_parquet(dir: &Path, out: &mut Vec<PathBuf>) -> Result<(), String> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| format!("cannot list: {e}"))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            collect_parquet(&p, out)?;
        } else if p.extension().and_then(|e| e.to_str()) == Some("parquet") {
            out.push(p);
        }
    }
    Ok(())
}

type Mapped = (Vec<KeySpec>, Vec<ChannelSource>, Vec<String>);

/// Output keys: first the mapped ones (in rule order), then every unmapped feature
/// under its own LeRobot name (sorted by name). A feature used by a rule is not
/// also written under its own name.
fn map_features(
    features: &[Feature],
    rules: &[MapRule],
    keep_compressed: bool,
    info_path: &Path,
) -> Result<Mapped, LeRobotError> {
    let image_key = |target: &str, f: &Feature| -> (KeySpec, ChannelSource) {
        let (h, w) = image_hw(f);
        let mut spec = KeySpec::new(target, DType::Uint8, vec![h, w, 3]);
        let feature = f.name.clone();
        let src = match f.storage {
            Storage::Video => ChannelSource::Video { feature },
            _ if keep_compressed => {
                spec.compressed = true;
                ChannelSource::EncodedImage { feature }
            }
            _ => ChannelSource::Image { feature },
        };
        (spec, src)
    };
    let mut keys = Vec::new();
    let mut sources = Vec::new();
    let mut used: Vec<&str> = Vec::new();
    for r in rules {
        let Some(f) = r.sources.iter().find_map(|s| features.iter().find(|f| &f.name == s)) else {
            return Err(LeRobotError::Usage(format!(
                "{}: mapping `{}`: the dataset has no feature {} (it has: {})",
                info_path.display(),
                r.target,
                r.sources.iter().map(|s| format!("`{s}`")).collect::<Vec<_>>().join(" or "),
                features.iter().map(|f| f.name.as_str()).collect::<Vec<_>>().join(", ")
            )));
        };
        if keys.iter().any(|k: &KeySpec| k.key == r.target) {
            return Err(LeRobotError::Usage(format!("mapping: `{}` is the target of two rules", r.target)));
        }
        used.push(&f.name);
        let (spec, src) = match f.storage {
            Storage::Video | Storage::Image => {
                if r.range.is_some() || r.cast.is_some() {
                    return Err(LeRobotError::Usage(format!(
                        "mapping `{}`: `{}` is an image feature; ranges and casts apply to vectors",
                        r.target, f.name
                    )));
                }
                image_key(&r.target, f)
            }
            Storage::Numeric(dt) => {
                let width = f.width();
                let (start, end) = r.range.unwrap_or((0, width));
                if end > width {
                    return Err(LeRobotError::Usage(format!(
                        "mapping `{}`: range {start}:{end} is outside `{}` ({width} values)",
                        r.target, f.name
                    )));
                }
                let out_dt = r.cast.unwrap_or(dt);
                if r.cast.is_some() && !(dt.is_float() || dt.size() <= 4) {
                    return Err(LeRobotError::Usage(format!(
                        "mapping `{}`: cannot cast {} exactly to {}",
                        r.target, f.name, out_dt
                    )));
                }
                (
                    KeySpec::new(&r.target, out_dt, vec![end - start]),
                    ChannelSource::Column { feature: f.name.clone(), dtype: dt, width, start, end },
                )
            }
            Storage::Skipped => {
                return Err(LeRobotError::Usage(format!(
                    "mapping `{}`: `{}` has dtype {}, which the format does not carry",
                    r.target, f.name, f.dtype
                )))
            }
        };
        keys.push(spec);
        sources.push(src);
    }
    let mut skipped = Vec::new();
    for f in features {
        if BOOKKEEPING.contains(&f.name.as_str()) || used.contains(&f.name.as_str()) {
            continue;
        }
        let (spec, src) = match f.storage {
            Storage::Video | Storage::Image => image_key(&f.name, f),
            Storage::Numeric(dt) => {
                let width = f.width();
                let shape = if f.shape.is_empty() { vec![1] } else { f.shape.clone() };
                (
                    KeySpec::new(&f.name, dt, shape),
                    ChannelSource::Column { feature: f.name.clone(), dtype: dt, width, start: 0, end: width },
                )
            }
            Storage::Skipped => {
                skipped.push(format!("{} ({})", f.name, f.dtype));
                continue;
            }
        };
        if keys.iter().any(|k: &KeySpec| k.topic == spec.topic) {
            return Err(LeRobotError::Usage(format!(
                "feature `{}` lands on topic {} that another key already uses; hint: map it with --map",
                f.name, spec.topic
            )));
        }
        keys.push(spec);
        sources.push(src);
    }
    if keys.is_empty() {
        return Err(ferr(info_path, "has no feature the format carries"));
    }
    Ok((keys, sources, skipped))
}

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
                    video::decode_image(img, h, w, &mut data)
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
                    video::decode_image(img, h, w, &mut scratch)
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

/// The prepared file's name for a task: its text, lowercased, runs of characters
/// outside `[a-z0-9]` replaced by `_`, at most 120 characters.
pub fn task_file_stem(task: &str) -> String {
    let mut s = String::new();
    for c in task.to_lowercase().chars() {
        if c.is_ascii_alphanumeric() {
            s.push(c);
        } else if !s.ends_with('_') {
            s.push('_');
        }
    }
    let s = s.trim_matches('_');
    let s: String = s.chars().take(120).collect();
    if s.is_empty() {
        "task".into()
    } else {
        s.trim_end_matches('_').to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_parse_and_unknown_majors_are_refused() {
        assert_eq!(LeRobotVersion::parse("v2.0"), Ok(LeRobotVersion::V2_0));
        assert_eq!(LeRobotVersion::parse("v2.1"), Ok(LeRobotVersion::V2_1));
        assert_eq!(LeRobotVersion::parse("v3.0"), Ok(LeRobotVersion::V3_0));
        assert_eq!(LeRobotVersion::parse("v3.1"), Ok(LeRobotVersion::V3_0));
        assert!(LeRobotVersion::parse("v1.6").unwrap_err().contains("not supported"));
        assert!(LeRobotVersion::parse("v4.0").is_err());
    }

    #[test]
    fn templates_fill_like_python_format() {
        let t = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4";
        let s = fill_template(
            t,
            &[("episode_chunk", Var::Int(1)), ("episode_index", Var::Int(1042)), ("video_key", Var::Str("cam".into()))],
        );
        assert_eq!(s.unwrap(), "videos/chunk-001/cam/episode_001042.mp4");
        assert!(fill_template("{nope}", &[]).is_err());
    }

    #[test]
    fn map_rules_parse() {
        let r = MapRule::parse("obs/gripper_states=observation.state|state[6:8]:f64").unwrap();
        assert_eq!(r.target, "obs/gripper_states");
        assert_eq!(r.sources, vec!["observation.state", "state"]);
        assert_eq!((r.range, r.cast), (Some((6, 8)), Some(DType::Float64)));
        assert!(MapRule::parse("a=b[3:1]").is_err());
        assert!(MapRule::parse("nope").is_err());
        assert!(MapRule::parse("a=b:f16").is_err());
        assert_eq!(Preset::Libero.rules().len(), 5);
    }

    #[test]
    fn task_names_become_file_stems() {
        assert_eq!(task_file_stem("Put the black bowl on the plate."), "put_the_black_bowl_on_the_plate");
        assert_eq!(task_file_stem("  ?? "), "task");
    }
}
