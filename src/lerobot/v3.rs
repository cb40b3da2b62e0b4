//! LeRobot v3.0 metadata: `meta/tasks.parquet`, `meta/stats.json` and the episodes
//! parquet files under `meta/episodes/` (each episode's row range
//! `dataset_from_index..dataset_to_index`, data file and per-camera video file and
//! start time). Several episodes share a parquet and an mp4, named by the
//! `{chunk_index}`, `{file_index}` (and `{video_key}`) fields of the templates.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::info::{Info, Var};
use super::table::{self, Column};
use super::{ferr, stats_json, EpisodePlan, LeRobotError, Meta};

/// Reads the v3.0 meta files of the dataset at `root` (whose `info.json` is `info`).
pub(super) fn read_meta(root: &Path, info: &Info) -> Result<Meta, LeRobotError> {
    let meta = root.join("meta");
    let video_keys = info.video_keys();
    let mut meta_files = Vec::new();
    let mut episodes = Vec::new();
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
    let tasks: BTreeMap<i64, String> = idx.into_iter().zip(texts.iter().cloned()).collect();
    meta_files.push(tp);
    let by_text: BTreeMap<&str, i64> = tasks.iter().map(|(i, s)| (s.as_str(), *i)).collect();
    let stats_text = stats_json(&meta, &mut meta_files)?;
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
            t.get(c).ok().and_then(Column::ints).ok_or_else(|| ferr(&f, format!("column `{c}` is not integers")))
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
            let data_file =
                info.data_file(root, &[("chunk_index", Var::Int(dc[r])), ("file_index", Var::Int(dfi[r]))])?;
            let mut videos = BTreeMap::new();
            for (k, c, fi, ts) in &vids {
                let vp = info.video_file(
                    root,
                    &[
                        ("video_key", Var::Str((*k).clone())),
                        ("chunk_index", Var::Int(c[r])),
                        ("file_index", Var::Int(fi[r])),
                    ],
                )?;
                videos.insert((*k).clone(), (vp, ts[r]));
            }
            episodes.push(EpisodePlan {
                index,
                length: len[r].max(0) as usize,
                task_index,
                tasks: ep_tasks[r].clone(),
                data_file,
                rows: Some((from[r], to[r])),
                videos,
                stats: None,
            });
        }
        meta_files.push(f);
    }
    Ok(Meta { tasks, episodes, stats_text, meta_files })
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
