//! Which LeRobot dataset an input is: its dataset folder (a folder holding
//! `meta/info.json`, or a Hugging Face hub cache folder) and its closed codebase version.

use std::path::{Path, PathBuf};

use serde_json::Value;

use super::{ferr, LeRobotError};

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
    version_of(&info, &p)
}

/// The version `info` (read from `path`) declares in `codebase_version`.
pub(super) fn version_of(info: &Value, path: &Path) -> Result<LeRobotVersion, LeRobotError> {
    let v = info
        .get("codebase_version")
        .and_then(Value::as_str)
        .ok_or_else(|| ferr(path, "has no string `codebase_version`"))?;
    LeRobotVersion::parse(v).map_err(|m| ferr(path, m))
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
}
