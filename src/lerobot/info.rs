//! `meta/info.json`, typed: the fields every codebase version shares (version, fps,
//! features and how each is stored, path templates, chunk size), checked before any
//! other file is read.

use std::path::{Path, PathBuf};

use serde_json::Value;

use super::version::version_of;
use super::{ferr, LeRobotError, LeRobotVersion};
use crate::format::dtype::DType;

/// `meta/info.json`: the fields this tool reads, typed and checked, and the text
/// verbatim (kept in every output's metadata).
#[derive(Clone, Debug)]
pub struct Info {
    pub path: PathBuf,
    pub text: String,
    pub version: LeRobotVersion,
    /// `codebase_version` as written (`v2.1`).
    pub codebase_version: String,
    /// Frames per second, positive.
    pub fps: f64,
    pub features: Vec<Feature>,
    /// The data files' path template (v2.x: `{episode_chunk}`, `{episode_index}`; v3.0:
    /// `{chunk_index}`, `{file_index}`).
    pub data_path: String,
    /// The videos' path template (`{video_key}` besides the above); present when a
    /// feature is a video.
    pub video_path: Option<String>,
    /// v2.x: episodes per chunk folder (`chunks_size`, 1000 when absent).
    pub chunks_size: i64,
}

impl Info {
    /// Reads and checks `<root>/meta/info.json`.
    pub fn read(root: &Path) -> Result<Info, LeRobotError> {
        let info_path = root.join("meta").join("info.json");
        let info_text =
            std::fs::read_to_string(&info_path).map_err(|e| ferr(&info_path, format!("cannot read: {e}")))?;
        let info: Value = serde_json::from_str(&info_text).map_err(|e| ferr(&info_path, format!("not JSON: {e}")))?;
        let version = version_of(&info, &info_path)?;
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
        if features.iter().any(|f| f.storage == Storage::Video) && video_path.is_none() {
            return Err(ferr(&info_path, "has video features but no `video_path`"));
        }
        let chunks_size = info.get("chunks_size").and_then(Value::as_i64).unwrap_or(1000).max(1);
        Ok(Info {
            path: info_path,
            text: info_text,
            version,
            codebase_version,
            fps,
            features,
            data_path,
            video_path,
            chunks_size,
        })
    }

    /// The names of the video features, in `features` order.
    pub fn video_keys(&self) -> Vec<String> {
        self.features.iter().filter(|f| f.storage == Storage::Video).map(|f| f.name.clone()).collect()
    }

    /// Fills the data path template with `vars`.
    pub(super) fn data_file(&self, root: &Path, vars: &[(&str, Var)]) -> Result<PathBuf, LeRobotError> {
        Ok(root.join(fill_template(&self.data_path, vars).map_err(|m| ferr(&self.path, m))?))
    }

    /// Fills the video path template with `vars`.
    pub(super) fn video_file(&self, root: &Path, vars: &[(&str, Var)]) -> Result<PathBuf, LeRobotError> {
        let t = self.video_path.as_deref().unwrap_or_default();
        Ok(root.join(fill_template(t, vars).map_err(|m| ferr(&self.path, m))?))
    }
}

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
    /// Values per frame (1 for a scalar).
    pub fn width(&self) -> usize {
        self.shape.iter().product::<usize>().max(1)
    }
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
pub(super) fn image_hw(f: &Feature) -> (usize, usize) {
    if f.shape[2] == 3 {
        (f.shape[0], f.shape[1])
    } else {
        (f.shape[1], f.shape[2])
    }
}

/// Formats a LeRobot path template (`data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`).
pub(super) fn fill_template(t: &str, vars: &[(&str, Var)]) -> Result<String, String> {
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

pub(super) enum Var {
    Int(i64),
    Str(String),
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
