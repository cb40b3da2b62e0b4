//! Source files → prepared MCAP files, every conversion in one place: the closed
//! [`SourceFormat`], options, outcomes and errors shared by all; LIBERO's conversion
//! ([`libero`]), LeRobot's ([`lerobot`]), and the way back from a prepared file to
//! LIBERO's HDF5 ([`export`]). The readers of the sources (`crate::libero`,
//! `crate::lerobot`) know nothing of this module.

pub mod export;
pub mod lerobot;
mod libero;
mod output;

use std::path::{Path, PathBuf};

use crate::format::writer::WriterOptions;
use crate::lerobot::{LeRobotError, LeRobotVersion, MapRule};
use crate::libero::LiberoError;

/// The input formats `convert` reads. A closed enum: adding one is a compile error at
/// every place that must handle it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SourceFormat {
    /// One LIBERO HDF5 demonstration file per task.
    LiberoHdf5,
    /// A LeRobot dataset folder (one output per task).
    LeRobot(LeRobotVersion),
}

impl SourceFormat {
    /// The format of a path: a LeRobot dataset folder (or hub cache folder) from its
    /// `meta/info.json`, a LIBERO file from its extension; `None` when it is not an input.
    /// A LeRobot folder of a version this tool does not read is an error.
    pub fn detect(path: &Path) -> Result<Option<SourceFormat>, ConvertError> {
        if path.is_dir() {
            return match crate::lerobot::dataset_root(path) {
                Some(root) => Ok(Some(SourceFormat::LeRobot(crate::lerobot::detect_version(&root)?))),
                None => Ok(None),
            };
        }
        Ok(match path.extension().and_then(|e| e.to_str()) {
            Some("hdf5" | "h5") => Some(SourceFormat::LiberoHdf5),
            _ => None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            SourceFormat::LiberoHdf5 => "libero_hdf5",
            SourceFormat::LeRobot(LeRobotVersion::V2_0) => "lerobot_v2.0",
            SourceFormat::LeRobot(LeRobotVersion::V2_1) => "lerobot_v2.1",
            SourceFormat::LeRobot(LeRobotVersion::V3_0) => "lerobot_v3.0",
        }
    }
}

#[derive(Clone, Debug)]
pub struct ConvertOptions {
    pub writer: WriterOptions,
    /// Replace an existing output that was converted from a different source.
    pub overwrite: bool,
    /// LeRobot: feature mapping rules, applied in order.
    pub map_rules: Vec<MapRule>,
    /// LeRobot: a frame serves a timestamp when within this many seconds of it.
    pub video_tolerance_s: f64,
    /// LeRobot: FFmpeg decoding threads per camera (0: FFmpeg decides).
    pub decode_threads: usize,
}

impl Default for ConvertOptions {
    fn default() -> Self {
        ConvertOptions {
            writer: WriterOptions::default(),
            overwrite: false,
            map_rules: Vec::new(),
            video_tolerance_s: 1e-4,
            decode_threads: 0,
        }
    }
}

#[derive(Debug)]
pub enum Outcome {
    Written {
        output: PathBuf,
        episodes: usize,
        steps: usize,
        input_bytes: u64,
        output_bytes: u64,
        /// Episodes left out, one message each (file, episode, why).
        skipped: Vec<String>,
    },
    /// The output exists and was converted from this very source by this format version.
    UpToDate { output: PathBuf },
}

#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    #[error(transparent)]
    Libero(#[from] LiberoError),
    #[error(transparent)]
    LeRobot(#[from] LeRobotError),
    #[error("{0}: every episode failed; first: {1}")]
    AllEpisodesFailed(PathBuf, String),
    #[error("{0}: cannot read: {1}")]
    Read(PathBuf, std::io::Error),
    #[error("{0}: cannot write: {1}")]
    Write(PathBuf, String),
    #[error("{0}: already exists and was converted from another source; hint: pass --overwrite to replace it")]
    Exists(PathBuf),
}

/// The prepared file's name for a source file.
pub fn output_name(input: &Path) -> String {
    let stem = input.file_stem().and_then(|s| s.to_str()).unwrap_or("task");
    format!("{stem}.mcap")
}

/// Converts one source file into `out_dir`. `progress` receives input bytes as they are done.
pub fn convert_file(
    input: &Path,
    out_dir: &Path,
    opts: &ConvertOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Outcome, ConvertError> {
    match SourceFormat::detect(input)? {
        Some(SourceFormat::LiberoHdf5) | None => libero::convert_libero(input, out_dir, opts, progress),
        Some(SourceFormat::LeRobot(_)) => Err(ConvertError::LeRobot(LeRobotError::Usage(format!(
            "{}: is a LeRobot dataset; it converts task by task (convert::lerobot::task_jobs, convert_task)",
            input.display()
        )))),
    }
}
