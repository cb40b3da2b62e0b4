//! LeRobot v2.0 and v2.1 metadata: `meta/tasks.jsonl`, `meta/episodes.jsonl`, the
//! per-episode statistics of `meta/episodes_stats.jsonl` (v2.1) and `meta/stats.json`.
//! One parquet per episode and one mp4 per episode and camera, named by the
//! `{episode_chunk}`, `{episode_index}` (and `{video_key}`) fields of the templates.

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::Value;

use super::info::{Info, Var};
use super::{ferr, stats_json, EpisodePlan, LeRobotError, Meta};

/// Reads the v2.x meta files of the dataset at `root` (whose `info.json` is `info`).
pub(super) fn read_meta(root: &Path, info: &Info) -> Result<Meta, LeRobotError> {
    let meta = root.join("meta");
    let video_keys = info.video_keys();
    let mut meta_files = Vec::new();
    let mut episodes = Vec::new();
    let tp = meta.join("tasks.jsonl");
    let mut tasks = BTreeMap::new();
    for v in read_jsonl(&tp)? {
        let i = int_field(&v, "task_index", &tp, "a line")?;
        let s = v.get("task").and_then(Value::as_str).ok_or_else(|| ferr(&tp, "a line has no string `task`"))?;
        tasks.insert(i, s.to_string());
    }
    meta_files.push(tp.clone());
    let by_text: BTreeMap<&str, i64> = tasks.iter().map(|(i, s)| (s.as_str(), *i)).collect();
    let mut stats: BTreeMap<i64, Value> = BTreeMap::new();
    if info.version.episodes_stats_jsonl() {
        let sp = meta.join("episodes_stats.jsonl");
        if sp.is_file() {
            for v in read_jsonl(&sp)? {
                let i = int_field(&v, "episode_index", &sp, "a line")?;
                stats.insert(i, v.get("stats").cloned().unwrap_or(Value::Null));
            }
            meta_files.push(sp);
        }
    }
    let stats_text = stats_json(&meta, &mut meta_files)?;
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
        let chunk = index / info.chunks_size;
        let data_file =
            info.data_file(root, &[("episode_chunk", Var::Int(chunk)), ("episode_index", Var::Int(index))])?;
        let mut videos = BTreeMap::new();
        for k in &video_keys {
            let vp = info.video_file(
                root,
                &[
                    ("episode_chunk", Var::Int(chunk)),
                    ("episode_index", Var::Int(index)),
                    ("video_key", Var::Str(k.clone())),
                ],
            )?;
            videos.insert(k.clone(), (vp, 0.0));
        }
        episodes.push(EpisodePlan {
            index,
            length: length.max(0) as usize,
            task_index,
            tasks: ep_tasks,
            data_file,
            rows: None,
            videos,
            stats: stats.get(&index).cloned(),
        });
    }
    meta_files.push(ep);
    Ok(Meta { tasks, episodes, stats_text, meta_files })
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
