//! Reads prepared files: the API later stages (cache-embeddings, the learner) use.
//!
//! Opening reads only the summary and the metadata records. Reading an episode
//! decompresses only the chunks that hold the requested channels within that episode's
//! time range; iterating windows holds one episode of the requested channels at a time.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use memmap2::Mmap;

use super::container::{check_format, Container, ContainerError};
use super::dtype::Array;
use super::msgs::{self, EpisodeMarker, MessageKind};
use super::{meta, step_time_ns, EpisodeInfo, KeySpec, EPISODE_TOPIC, FORMAT_VERSION};

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("{0}: cannot open: {1}")]
    Io(PathBuf, std::io::Error),
    #[error("{0}: not a readable MCAP file: {1}")]
    Mcap(PathBuf, mcap::McapError),
    #[error("{0}: {1}")]
    Format(PathBuf, String),
}

/// An open prepared file.
pub struct PreparedFile {
    path: PathBuf,
    mmap: Mmap,
    summary: mcap::Summary,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    keys: Vec<KeySpec>,
    episodes: Vec<EpisodeInfo>,
    key_channels: Vec<u16>,
    episode_channel: u16,
    rate_hz: f64,
}

impl PreparedFile {
    pub fn open(path: impl AsRef<Path>) -> Result<PreparedFile, ReadError> {
        let path = path.as_ref().to_path_buf();
        let fmt = |m: String| ReadError::Format(path.clone(), m);
        let c = Container::map(&path).map_err(|e| match e {
            ContainerError::Io(e) => ReadError::Io(path.clone(), e),
            ContainerError::Mcap(e) => ReadError::Mcap(path.clone(), e),
            e => fmt(e.to_string()),
        })?;
        let info = c.record(meta::INFO).map_err(|e| fmt(e.to_string()))?;
        check_format(meta::INFO, info, None, FORMAT_VERSION).map_err(|e| fmt(e.to_string()))?;
        let rate_hz: f64 = info
            .get("control_rate_hz")
            .and_then(|r| r.parse().ok())
            .filter(|r: &f64| *r > 0.0)
            .ok_or_else(|| fmt("metadata `dmpel`: control_rate_hz missing or not a positive number".into()))?;
        let Container { bytes: mmap, summary, metadata } = c;
        let json_record = |name: &str| -> Result<&str, ReadError> {
            metadata
                .get(name)
                .and_then(|m| m.get("json"))
                .map(String::as_str)
                .ok_or_else(|| fmt(format!("missing metadata record `{name}`")))
        };
        let keys: Vec<KeySpec> = serde_json::from_str(json_record(meta::KEYS)?)
            .map_err(|e| fmt(format!("metadata `{}`: {e}", meta::KEYS)))?;
        let episodes: Vec<EpisodeInfo> = serde_json::from_str(json_record(meta::EPISODES)?)
            .map_err(|e| fmt(format!("metadata `{}`: {e}", meta::EPISODES)))?;
        let by_topic: HashMap<&str, u16> = summary.channels.values().map(|c| (c.topic.as_str(), c.id)).collect();
        let key_channels = keys
            .iter()
            .map(|k| {
                by_topic
                    .get(k.topic.as_str())
                    .copied()
                    .ok_or_else(|| fmt(format!("no channel for key `{}` (topic {})", k.key, k.topic)))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let episode_channel =
            by_topic.get(EPISODE_TOPIC).copied().ok_or_else(|| fmt(format!("no channel {EPISODE_TOPIC}")))?;
        Ok(PreparedFile { path, mmap, summary, metadata, keys, episodes, key_channels, episode_channel, rate_hz })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `dmpel` metadata record (task, instruction, provenance).
    pub fn info(&self) -> &BTreeMap<String, String> {
        &self.metadata[meta::INFO]
    }

    pub fn metadata(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata.get(name)
    }

    pub fn all_metadata(&self) -> &BTreeMap<String, BTreeMap<String, String>> {
        &self.metadata
    }

    pub fn summary(&self) -> &mcap::Summary {
        &self.summary
    }

    pub fn bytes(&self) -> &[u8] {
        &self.mmap
    }

    pub fn keys(&self) -> &[KeySpec] {
        &self.keys
    }

    pub fn key(&self, key: &str) -> Option<&KeySpec> {
        self.keys.iter().find(|k| k.key == key)
    }

    pub fn episodes(&self) -> &[EpisodeInfo] {
        &self.episodes
    }

    pub fn rate_hz(&self) -> f64 {
        self.rate_hz
    }

    /// The language instruction of the task.
    pub fn instruction(&self) -> &str {
        self.info().get("language_instruction").map(String::as_str).unwrap_or("")
    }

    fn err(&self, msg: String) -> ReadError {
        ReadError::Format(self.path.clone(), msg)
    }

    fn episode(&self, ep: usize) -> Result<&EpisodeInfo, ReadError> {
        self.episodes
            .get(ep)
            .ok_or_else(|| self.err(format!("episode {ep} out of range ({} episodes)", self.episodes.len())))
    }

    fn key_index(&self, key: &str) -> Result<usize, ReadError> {
        self.keys.iter().position(|k| k.key == key).ok_or_else(|| {
            let known: Vec<&str> = self.keys.iter().map(|k| k.key.as_str()).collect();
            self.err(format!("no key `{key}`; the file has: {}", known.join(", ")))
        })
    }

    /// Chunks holding any of `channels` with messages in [start, end].
    fn chunks_for(&self, channels: &[u16], start: u64, end: u64) -> Vec<&mcap::records::ChunkIndex> {
        let mut v: Vec<_> = self
            .summary
            .chunk_indexes
            .iter()
            .filter(|c| c.message_start_time <= end && c.message_end_time >= start)
            .filter(|c| channels.iter().any(|id| c.message_index_offsets.contains_key(id)))
            .collect();
        v.sort_by_key(|c| c.chunk_start_offset);
        v
    }

    /// The marker of episode `ep` (its source name and attributes).
    pub fn episode_marker(&self, ep: usize) -> Result<EpisodeMarker, ReadError> {
        let info = self.episode(ep)?;
        for c in self.chunks_for(&[self.episode_channel], info.start_ns, info.start_ns) {
            for m in self.summary.stream_chunk(&self.mmap, c).map_err(|e| ReadError::Mcap(self.path.clone(), e))? {
                let m = m.map_err(|e| ReadError::Mcap(self.path.clone(), e))?;
                if m.channel.id == self.episode_channel && m.log_time == info.start_ns {
                    let (_, marker) =
                        msgs::decode_episode(&m.data).map_err(|e| self.err(format!("{EPISODE_TOPIC}: {e}")))?;
                    return Ok(marker);
                }
            }
        }
        Err(self.err(format!("episode {ep} ({}) has no marker on {EPISODE_TOPIC}", info.name)))
    }

    /// Reads one channel of one episode: shape (steps, *row shape).
    pub fn read_channel(&self, ep: usize, key: &str) -> Result<Array, ReadError> {
        let mut v = self.read_episode(ep, &[key])?;
        Ok(v.remove(0))
    }

    /// Reads several channels of one episode, decompressing each needed chunk once.
    pub fn read_episode(&self, ep: usize, keys: &[&str]) -> Result<Vec<Array>, ReadError> {
        let info = self.episode(ep)?.clone();
        let idx: Vec<usize> = keys.iter().map(|k| self.key_index(k)).collect::<Result<_, _>>()?;
        let n = info.num_steps;
        let mut out: Vec<Array> = idx
            .iter()
            .map(|&k| {
                let s = &self.keys[k];
                let mut shape = vec![n];
                shape.extend_from_slice(&s.shape);
                Array::new(s.dtype, shape, vec![0u8; n * s.row_bytes()])
            })
            .collect();
        let mut seen: Vec<Vec<bool>> = idx.iter().map(|_| vec![false; n]).collect();
        let slot: HashMap<u16, usize> = idx.iter().enumerate().map(|(j, &k)| (self.key_channels[k], j)).collect();
        let channels: Vec<u16> = slot.keys().copied().collect();
        let end = if n == 0 { info.start_ns } else { step_time_ns(info.start_ns, n - 1, self.rate_hz) };
        let period = 1e9 / self.rate_hz;
        for c in self.chunks_for(&channels, info.start_ns, end) {
            let stream = self.summary.stream_chunk(&self.mmap, c).map_err(|e| ReadError::Mcap(self.path.clone(), e))?;
            for m in stream {
                let m = m.map_err(|e| ReadError::Mcap(self.path.clone(), e))?;
                let Some(&j) = slot.get(&m.channel.id) else { continue };
                if m.log_time < info.start_ns || m.log_time > end {
                    continue;
                }
                let spec = &self.keys[idx[j]];
                let i = ((m.log_time - info.start_ns) as f64 / period).round() as usize;
                let where_ = || format!("{} step {i} of episode {ep} ({})", spec.topic, info.name);
                if step_time_ns(info.start_ns, i, self.rate_hz) != m.log_time {
                    return Err(self.err(format!(
                        "{}: log_time {} is off the {} Hz timeline",
                        where_(),
                        m.log_time,
                        self.rate_hz
                    )));
                }
                let kind = kind_of(spec);
                let step = msgs::decode_step(kind, &m.data).map_err(|e| self.err(format!("{}: {e}", where_())))?;
                let decoded;
                let data = if kind == MessageKind::CompressedImage {
                    let mut rgb = Vec::with_capacity(spec.row_bytes());
                    super::image::decode_image(step.data, spec.shape[0], spec.shape[1], &mut rgb)
                        .map_err(|e| self.err(format!("{}: {e}", where_())))?;
                    decoded = rgb;
                    &decoded[..]
                } else {
                    step.data
                };
                if kind != MessageKind::CompressedImage && step.shape != spec.shape {
                    return Err(self.err(format!(
                        "{}: shape {:?}, channel declares {:?}",
                        where_(),
                        step.shape,
                        spec.shape
                    )));
                }
                if seen[j][i] {
                    return Err(self.err(format!("{}: duplicate message", where_())));
                }
                seen[j][i] = true;
                let rb = spec.row_bytes();
                out[j].data[i * rb..(i + 1) * rb].copy_from_slice(data);
            }
        }
        for (j, s) in seen.iter().enumerate() {
            if let Some(i) = s.iter().position(|&b| !b) {
                let spec = &self.keys[idx[j]];
                return Err(self.err(format!(
                    "{}: episode {ep} ({}) has {} of {n} steps; first missing step {i}",
                    spec.topic,
                    info.name,
                    s.iter().filter(|&&b| b).count()
                )));
            }
        }
        Ok(out)
    }

    /// Fixed-length windows over every episode in order, one episode in memory at a time.
    pub fn windows<'a>(&'a self, keys: &[&str], spec: WindowSpec) -> Windows<'a> {
        Windows {
            file: self,
            keys: keys.iter().map(|s| s.to_string()).collect(),
            spec,
            ep: 0,
            current: None,
            start: 0,
            failed: false,
        }
    }
}

fn kind_of(spec: &KeySpec) -> MessageKind {
    spec.message_kind()
}

/// How windows are cut from an episode.
#[derive(Clone, Copy, Debug)]
pub struct WindowSpec {
    /// Steps per window (the policy's context T).
    pub len: usize,
    /// Steps between window starts.
    pub stride: usize,
    /// Also start windows near the end, padding them by repeating the last step
    /// (what LIBERO's sequence dataset does); otherwise only full windows.
    pub pad_end: bool,
}

impl Default for WindowSpec {
    fn default() -> Self {
        WindowSpec { len: 10, stride: 1, pad_end: true }
    }
}

/// A window: `arrays[i]` holds key `i` with shape (len, *row shape).
#[derive(Clone, Debug)]
pub struct Window {
    pub episode: usize,
    pub start: usize,
    /// Steps that are real data; the rest repeat the last step.
    pub valid: usize,
    pub arrays: Vec<Array>,
}

pub struct Windows<'a> {
    file: &'a PreparedFile,
    keys: Vec<String>,
    spec: WindowSpec,
    ep: usize,
    current: Option<(Vec<Array>, usize)>,
    start: usize,
    failed: bool,
}

impl Iterator for Windows<'_> {
    type Item = Result<Window, ReadError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed || self.spec.len == 0 {
            return None;
        }
        loop {
            if let Some((arrays, n)) = &self.current {
                let n = *n;
                let fits = if self.spec.pad_end { self.start < n } else { self.start + self.spec.len <= n };
                if fits {
                    let start = self.start;
                    self.start += self.spec.stride.max(1);
                    let valid = (n - start).min(self.spec.len);
                    let arrays = arrays.iter().map(|a| cut(a, start, self.spec.len, n)).collect();
                    return Some(Ok(Window { episode: self.ep - 1, start, valid, arrays }));
                }
                self.current = None;
            }
            if self.ep >= self.file.episodes.len() {
                return None;
            }
            let keys: Vec<&str> = self.keys.iter().map(String::as_str).collect();
            match self.file.read_episode(self.ep, &keys) {
                Ok(arrays) => {
                    self.current = Some((arrays, self.file.episodes[self.ep].num_steps));
                    self.start = 0;
                    self.ep += 1;
                }
                Err(e) => {
                    self.failed = true;
                    return Some(Err(e));
                }
            }
        }
    }
}

/// Rows [start, start+len) of `a` (n rows), the last row repeated past the end.
fn cut(a: &Array, start: usize, len: usize, n: usize) -> Array {
    let rb = a.data.len().checked_div(n).unwrap_or(0);
    let mut data = Vec::with_capacity(len * rb);
    for i in start..start + len {
        let r = i.min(n - 1);
        data.extend_from_slice(&a.data[r * rb..(r + 1) * rb]);
    }
    let mut shape = a.shape.clone();
    shape[0] = len;
    Array::new(a.dtype, shape, data)
}
