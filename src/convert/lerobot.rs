//! A LeRobot dataset → prepared MCAP files, one per task.
//!
//! Per output, three kinds of threads at once: one reads the parquet rows of each
//! episode in turn, one per camera decodes that episode's frames (its `VideoCursor`
//! stays open across the episodes of a file), and the caller's thread encodes and
//! writes. Channels between them hold at most two episodes, so memory is bounded by a
//! few episodes whatever the dataset's size.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::{Arc, Mutex};

use sha2::{Digest, Sha256};

use super::{output, ConvertError, ConvertOptions, Outcome, SourceFormat};
use crate::format::attrs::{Attr, AttrMap};
use crate::format::dtype::{Array, DType};
use crate::format::meta;
use crate::format::writer::{PreparedWriter, Rows, WriteError};
use crate::hash::sha256_file;
use crate::lerobot::video::VideoCursor;
use crate::lerobot::{self, ChannelSource, DataFile, EpisodePlan, LeRobotError, LeRobotVersion, OwnedRows, Plan};

/// The image orientation of LeRobot frames: as the video shows them, row 0 at the top.
pub const IMAGE_CONVENTION: &str = "opencv";

/// One output: the episodes of one task.
#[derive(Clone, Debug)]
pub struct TaskJob {
    pub plan: Arc<Plan>,
    pub task_index: i64,
    pub task: String,
    /// `<stem>.mcap`.
    pub output_name: String,
    /// Indices into `plan.episodes`, in episode order.
    pub episodes: Vec<usize>,
    /// Frames of these episodes (for progress).
    pub frames: u64,
    /// Shared across the jobs of one dataset: files hashed once.
    pub hashes: Arc<HashCache>,
}

/// SHA-256 of source files, computed once per file.
#[derive(Debug, Default)]
pub struct HashCache(Mutex<BTreeMap<PathBuf, Hashed>>);

/// A file's (bytes, SHA-256), or why it could not be read.
type Hashed = Result<(u64, String), String>;

impl HashCache {
    fn get(&self, path: &Path) -> Hashed {
        if let Some(v) = self.0.lock().ok().and_then(|m| m.get(path).cloned()) {
            return v;
        }
        let r = std::fs::metadata(path).and_then(|m| Ok((m.len(), sha256_file(path)?))).map_err(|e| e.to_string());
        if let Ok(mut m) = self.0.lock() {
            m.insert(path.to_path_buf(), r.clone());
        }
        r
    }
}

/// Groups the plan's episodes by task, one job per task, named after the task text
/// (`_task<index>` appended where two texts give the same name).
pub fn task_jobs(plan: Plan) -> Vec<TaskJob> {
    let plan = Arc::new(plan);
    let hashes = Arc::new(HashCache::default());
    let mut by_task: BTreeMap<i64, Vec<usize>> = BTreeMap::new();
    for (i, e) in plan.episodes.iter().enumerate() {
        by_task.entry(e.task_index).or_default().push(i);
    }
    let mut stems: BTreeMap<String, usize> = BTreeMap::new();
    for t in by_task.keys() {
        *stems.entry(task_file_stem(&plan.tasks[t])).or_default() += 1;
    }
    by_task
        .into_iter()
        .map(|(task_index, episodes)| {
            let task = plan.tasks[&task_index].clone();
            let stem = task_file_stem(&task);
            let stem = if stems[&stem] > 1 { format!("{stem}_task{task_index}") } else { stem };
            let frames = episodes.iter().map(|&i| plan.episodes[i].length as u64).sum();
            TaskJob {
                plan: plan.clone(),
                task_index,
                task,
                output_name: format!("{stem}.mcap"),
                episodes,
                frames,
                hashes: hashes.clone(),
            }
        })
        .collect()
}

impl TaskJob {
    /// Every source file this output reads, relative to the dataset root, sorted.
    fn files(&self) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = self.plan.meta_files.clone();
        for &i in &self.episodes {
            let e = &self.plan.episodes[i];
            v.push(e.data_file.clone());
            for (feature, (p, _)) in &e.videos {
                if self.plan.sources.iter().any(|s| matches!(s, ChannelSource::Video { feature: f } if f == feature)) {
                    v.push(p.clone());
                }
            }
        }
        v.sort();
        v.dedup();
        v
    }

    /// The provenance digest: SHA-256 of the list of (path, bytes, SHA-256) of every
    /// source file, plus the list itself (JSON) and the total bytes.
    fn digest(&self) -> (String, String, u64) {
        let mut h = Sha256::new();
        let mut list = Vec::new();
        let mut total = 0u64;
        for p in self.files() {
            let rel = p.strip_prefix(&self.plan.root).unwrap_or(&p).to_string_lossy().into_owned();
            let entry = match self.hashes.get(&p) {
                Ok((bytes, sha)) => {
                    total += bytes;
                    serde_json::json!({"path": rel, "bytes": bytes, "sha256": sha})
                }
                Err(e) => serde_json::json!({"path": rel, "error": e}),
            };
            h.update(entry.to_string().as_bytes());
            h.update(b"\n");
            list.push(entry);
        }
        // The mapping changes the output, so it is part of what the output is from.
        for r in &self.plan.keys {
            h.update(format!("key {} {} {:?}\n", r.key, r.dtype, r.shape).as_bytes());
        }
        for s in &self.plan.sources {
            h.update(format!("source {s:?}\n").as_bytes());
        }
        (format!("{:x}", h.finalize()), serde_json::Value::Array(list).to_string(), total)
    }
}

/// The dataset's folder name; for a hub cache snapshot, `datasets--org--name@<revision>`.
fn dataset_name(root: &Path) -> String {
    let name = |p: &Path| p.file_name().and_then(|s| s.to_str()).unwrap_or("").to_string();
    match root.parent() {
        Some(parent) if name(parent) == "snapshots" => {
            format!("{}@{}", parent.parent().map(name).unwrap_or_default(), name(root))
        }
        _ => name(root),
    }
}

fn ep_err(path: &Path, episode: i64, msg: impl Into<String>) -> String {
    LeRobotError::Episode { path: path.to_path_buf(), episode, msg: msg.into() }.to_string()
}

fn episode_attrs(plan: &Plan, e: &EpisodePlan) -> AttrMap {
    let int = |v: i64| Attr::from_array(&Array::new(DType::Int64, vec![], v.to_le_bytes().to_vec()));
    let mut m = AttrMap::new();
    if let Ok(a) = int(e.index) {
        m.insert("episode_index".into(), a);
    }
    if let Ok(a) = int(e.length as i64) {
        m.insert("length".into(), a);
    }
    if let Ok(a) = int(e.task_index) {
        m.insert("task_index".into(), a);
    }
    let rel = |p: &Path| p.strip_prefix(&plan.root).unwrap_or(p).to_string_lossy().into_owned();
    m.insert("tasks".into(), Attr::Utf8 { value: serde_json::to_string(&e.tasks).unwrap_or_default() });
    m.insert("data_file".into(), Attr::Utf8 { value: rel(&e.data_file) });
    for (k, (p, from)) in &e.videos {
        m.insert(format!("video_file/{k}"), Attr::Utf8 { value: rel(p) });
        if let Ok(a) = Attr::from_array(&Array::new(DType::Float64, vec![], from.to_le_bytes().to_vec())) {
            m.insert(format!("video_from_timestamp/{k}"), a);
        }
    }
    if let Some(s) = &e.stats {
        m.insert("stats".into(), Attr::Utf8 { value: s.to_string() });
    }
    m
}

type RowsResult = Result<lerobot::EpisodeRows, String>;
type Frames = Option<Result<Vec<u8>, String>>;

/// The parquet side: each episode's rows, in turn; the timestamps go to the cameras.
fn rows_stage(job: &TaskJob, to_cams: Vec<SyncSender<Option<Vec<f64>>>>, to_writer: SyncSender<RowsResult>) {
    let plan = &*job.plan;
    let mut cache: Option<Result<DataFile, (PathBuf, String)>> = None;
    for &i in &job.episodes {
        let e = &plan.episodes[i];
        let fresh = !matches!(&cache, Some(Ok(f)) if f.path == e.data_file)
            && !matches!(&cache, Some(Err((p, _))) if *p == e.data_file);
        if fresh {
            cache = Some(lerobot::read_data_file(plan, &e.data_file).map_err(|m| (e.data_file.clone(), m)));
        }
        let r = match &cache {
            Some(Ok(f)) => lerobot::episode_rows(plan, e, f).map_err(|m| ep_err(&e.data_file, e.index, m)),
            Some(Err((p, m))) => Err(ep_err(p, e.index, m)),
            None => Err(ep_err(&e.data_file, e.index, "not read")),
        };
        let ts = r.as_ref().ok().map(|r| r.timestamps.clone());
        for c in &to_cams {
            if c.send(ts.clone()).is_err() {
                return;
            }
        }
        if to_writer.send(r).is_err() {
            return;
        }
    }
}

/// One camera: each episode's frames at `from_timestamp + timestamp`.
fn camera_stage(
    job: &TaskJob,
    feature: &str,
    shape: (usize, usize),
    opts: &ConvertOptions,
    from_rows: Receiver<Option<Vec<f64>>>,
    to_writer: SyncSender<Frames>,
) {
    let plan = &*job.plan;
    let mut cursor: Option<VideoCursor> = None;
    for &i in &job.episodes {
        let e = &plan.episodes[i];
        let Ok(ts) = from_rows.recv() else { return };
        let out = ts.map(|ts| {
            let (path, from) = e
                .videos
                .get(feature)
                .ok_or_else(|| ep_err(&plan.root, e.index, format!("no video for `{feature}`")))?;
            if cursor.as_ref().is_none_or(|c| c.path() != path.as_path()) {
                cursor = None;
                if !path.is_file() {
                    return Err(ep_err(path, e.index, "video file is missing"));
                }
                cursor = Some(VideoCursor::open(path, opts.decode_threads).map_err(|m| ep_err(path, e.index, m))?);
            }
            let c = cursor.as_mut().ok_or_else(|| ep_err(path, e.index, "no decoder"))?;
            let times: Vec<f64> = ts.iter().map(|t| from + t).collect();
            let mut frames = Vec::new();
            let r = c.read_frames(&times, opts.video_tolerance_s, shape.0, shape.1, &mut frames);
            if let Err(m) = r {
                cursor = None; // a failed stream is reopened for the next episode
                return Err(ep_err(path, e.index, m));
            }
            Ok(frames)
        });
        if to_writer.send(out).is_err() {
            return;
        }
    }
}

/// Converts one task of a LeRobot dataset into `out_dir/<job.output_name>`. Episodes
/// that fail are left out and listed in `Outcome::Written::skipped`; when all fail,
/// nothing is written. `progress` receives frames as they are done.
pub fn convert_task(
    job: &TaskJob,
    out_dir: &Path,
    opts: &ConvertOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Outcome, ConvertError> {
    let plan = &*job.plan;
    let output = out_dir.join(&job.output_name);
    // The digest is needed first only to compare with an existing output; otherwise the
    // sources are hashed while they are converted.
    let mut digest = None;
    if output.exists() && !opts.overwrite {
        let (sha, ..) = digest.insert(job.digest());
        if output::up_to_date(&output, sha) {
            progress(job.frames);
            return Ok(Outcome::UpToDate { output });
        }
        return Err(ConvertError::Exists(output));
    }
    let werr = |e: String| ConvertError::Write(output.clone(), e);
    let (w, tmp_path) = output::temp_output(out_dir, &output)?;
    let mut writer = PreparedWriter::new(w, plan.keys.clone(), plan.fps, IMAGE_CONVENTION, &opts.writer)
        .map_err(|e| werr(e.to_string()))?;
    let cams: Vec<(usize, String, (usize, usize))> = plan
        .sources
        .iter()
        .enumerate()
        .filter_map(|(k, s)| match s {
            ChannelSource::Video { feature } => {
                Some((k, feature.clone(), (plan.keys[k].shape[0], plan.keys[k].shape[1])))
            }
            _ => None,
        })
        .collect();
    let mut codecs: BTreeMap<String, String> = BTreeMap::new();
    type Done = (usize, usize, Vec<String>, (String, String, u64));
    let (steps, written, skipped, digest) = std::thread::scope(|scope| -> Result<Done, ConvertError> {
        let hasher = scope.spawn(|| digest.unwrap_or_else(|| job.digest()));
        let (rows_tx, rows_rx) = sync_channel::<RowsResult>(2);
        let mut ts_txs = Vec::new();
        let mut frame_rxs = Vec::new();
        for (_, feature, shape) in &cams {
            let (ts_tx, ts_rx) = sync_channel(2);
            let (fr_tx, fr_rx) = sync_channel::<Frames>(1);
            ts_txs.push(ts_tx);
            frame_rxs.push(fr_rx);
            let shape = *shape;
            scope.spawn(move || camera_stage(job, feature, shape, opts, ts_rx, fr_tx));
        }
        scope.spawn(move || rows_stage(job, ts_txs, rows_tx));
        let (mut steps, mut written, mut skipped) = (0usize, 0usize, Vec::new());
        for &i in &job.episodes {
            let e = &plan.episodes[i];
            let rows = rows_rx.recv().map_err(|_| werr("the parquet reader stopped".into()))?;
            let mut frames = Vec::with_capacity(cams.len());
            for rx in &frame_rxs {
                frames.push(rx.recv().map_err(|_| werr("a video decoder stopped".into()))?);
            }
            let mut problems: Vec<String> = Vec::new();
            let mut arrays = match rows {
                Ok(r) => r.arrays,
                Err(m) => {
                    problems.push(m);
                    Vec::new()
                }
            };
            for ((k, _, (h, w)), f) in cams.iter().zip(frames) {
                match f {
                    Some(Ok(data)) if problems.is_empty() => {
                        arrays[*k] = Some(OwnedRows::Array(Array::new(DType::Uint8, vec![e.length, *h, *w, 3], data)));
                    }
                    Some(Err(m)) => problems.push(m),
                    _ => {}
                }
            }
            if !problems.is_empty() {
                skipped.push(problems.join("; "));
                progress(e.length as u64);
                continue;
            }
            let owned: Vec<OwnedRows> = arrays.into_iter().flatten().collect();
            let rows: Vec<Rows> = owned
                .iter()
                .map(|o| match o {
                    OwnedRows::Array(a) => Rows::Array(a),
                    OwnedRows::Encoded(v) => Rows::Encoded(v),
                })
                .collect();
            writer.write_rows(&format!("episode_{:06}", e.index), &episode_attrs(plan, e), &rows).map_err(
                |e| match e {
                    WriteError::Data { key, msg } => werr(format!("{key}: {msg}")),
                    other => werr(other.to_string()),
                },
            )?;
            steps += e.length;
            written += 1;
            progress(e.length as u64);
        }
        let digest = hasher.join().map_err(|_| werr("hashing thread panicked".into()))?;
        Ok((steps, written, skipped, digest))
    })?;
    let (sha, files_json, source_bytes) = digest;
    if written == 0 {
        return Err(ConvertError::AllEpisodesFailed(output, skipped.first().cloned().unwrap_or_default()));
    }
    for (_, feature, _) in &cams {
        // v3.0 and v2.1 say `info`, v2.0 `video_info`.
        let info_json = serde_json::from_str::<serde_json::Value>(&plan.info_text).ok();
        let codec = ["info", "video_info"]
            .iter()
            .find_map(|k| {
                let ptr = format!("/features/{}/{k}/video.codec", feature.replace('~', "~0").replace('/', "~1"));
                info_json.as_ref()?.pointer(&ptr)?.as_str().map(str::to_string)
            })
            .unwrap_or_else(|| "unknown".into());
        codecs.insert(feature.clone(), codec);
    }
    let source_format = SourceFormat::LeRobot(plan.version);
    let dataset_name = dataset_name(&plan.root);
    let info = BTreeMap::from([
        ("source_format".to_string(), source_format.name().to_string()),
        ("source_file".to_string(), dataset_name),
        ("source_sha256".to_string(), sha),
        ("source_bytes".to_string(), source_bytes.to_string()),
        ("task".to_string(), job.output_name.trim_end_matches(".mcap").to_string()),
        ("language_instruction".to_string(), job.task.clone()),
        ("image_convention".to_string(), IMAGE_CONVENTION.to_string()),
        ("lerobot_codebase_version".to_string(), plan.codebase_version.clone()),
        ("lerobot_task_index".to_string(), job.task_index.to_string()),
        ("lerobot_fps".to_string(), format!("{}", plan.fps)),
        ("lerobot_video_codecs".to_string(), serde_json::to_string(&codecs).unwrap_or_default()),
        ("lerobot_skipped_features".to_string(), serde_json::to_string(&plan.skipped_features).unwrap_or_default()),
        ("lerobot_skipped_episodes".to_string(), skipped.len().to_string()),
    ]);
    let stats = match plan.version {
        LeRobotVersion::V2_1 if plan.stats_text.is_none() => {
            let per_ep: Vec<serde_json::Value> = job
                .episodes
                .iter()
                .map(|&i| &plan.episodes[i])
                .map(|e| serde_json::json!({"episode_index": e.index, "stats": e.stats}))
                .collect();
            Some(serde_json::Value::Array(per_ep).to_string())
        }
        LeRobotVersion::V2_0 | LeRobotVersion::V2_1 | LeRobotVersion::V3_0 => plan.stats_text.clone(),
    };
    let json = |v: String| BTreeMap::from([("json".to_string(), v)]);
    let mut extra = vec![
        (meta::LEROBOT_INFO.to_string(), json(plan.info_text.clone())),
        (meta::LEROBOT_FILES.to_string(), json(files_json)),
    ];
    if let Some(s) = stats {
        extra.push((meta::LEROBOT_STATS.to_string(), json(s)));
    }
    let w = writer.finish(info, extra).map_err(|e| werr(e.to_string()))?;
    let output_bytes = output::persist(w, tmp_path, &output)?;
    Ok(Outcome::Written { output, episodes: written, steps, input_bytes: source_bytes, output_bytes, skipped })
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
    fn task_names_become_file_stems() {
        assert_eq!(task_file_stem("Put the black bowl on the plate."), "put_the_black_bowl_on_the_plate");
        assert_eq!(task_file_stem("  ?? "), "task");
    }
}
