//! Embedding caches: one sidecar MCAP per prepared file (`<task>.clip.mcap`), written
//! under the same rules as the dataset (ros2 profile, ros2msg schemas, CDR, the same
//! log_times), and checked against their source and encoder before anyone trusts them.

use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, Write};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use half::f16;
use mcap::records::Metadata;
use memmap2::Mmap;

use super::clip::Readout;
use super::preprocess::{Flip, ImageSize, Preprocess};
use super::{EmbedError, Encoder, EncoderIdentity, StoreDType};
use crate::format::container::{check_format, Container, ContainerError};
use crate::format::dtype::DType;
use crate::format::msgs::{self, MessageKind, MESSAGE_ENCODING, SCHEMA_ENCODING};
use crate::format::reader::{PreparedFile, ReadError};
use crate::format::writer::WriterOptions;
use crate::format::{meta, step_time_ns, EpisodeInfo, KeySpec, TOOL};

/// `format` of a cache's `dmpel` record.
pub const CACHE_FORMAT: &str = "dmpel.embeddings";
pub const CACHE_FORMAT_VERSION: &str = "1";
/// Metadata record holding the encoder identity and preprocessing.
pub const EMBED_RECORD: &str = "dmpel.embeddings";
pub const INSTRUCTION_TOPIC: &str = "/embed/instruction";
/// What a cache's image embedding holds, as its metadata says it.
pub fn image_embedding(readout: Readout) -> String {
    match readout {
        Readout::Class => "vision_model pooled output (class token after post_layernorm), hidden_size values".into(),
        Readout::Grid(g) => format!(
            "vision_model readout grid:{g}: the class token, then the patch tokens averaged over {g}x{g} cells (row-major), each after post_layernorm, (1 + {}) x hidden_size values",
            g * g
        ),
    }
}
/// What the text vector is, recorded in the cache.
pub const TEXT_EMBEDDING: &str =
    "text_projection of the text_model output at the first end-of-text token, projection_dim values";

/// Topic of a camera's embeddings: `/embed/obs/agentview_rgb`.
pub fn embed_topic(camera: &KeySpec) -> String {
    format!("/embed{}", camera.topic)
}

/// Topic of a camera's tapped block inputs: `/tap/obs/agentview_rgb`.
pub fn tap_topic(camera: &KeySpec) -> String {
    format!("/tap{}", camera.topic)
}

/// The cache's name for a prepared file: `<task>.mcap` → `<task>.clip.mcap`.
pub fn cache_name(prepared: &Path) -> String {
    let stem = prepared.file_stem().and_then(|s| s.to_str()).unwrap_or("task");
    format!("{stem}.clip.mcap")
}

#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error(transparent)]
    Prepared(#[from] ReadError),
    #[error(transparent)]
    Encoder(#[from] EmbedError),
    #[error("{0}: cannot read: {1}")]
    Read(PathBuf, std::io::Error),
    #[error("{0}: cannot write: {1}")]
    Write(PathBuf, String),
    #[error("{0}: not a readable embedding cache: {1}")]
    Format(PathBuf, String),
    #[error("{cache}: stale embedding cache: {field} is `{recorded}`, expected `{expected}`\nhint: recompute it with `dmpel-data cache-embeddings {prepared} --overwrite` and the same encoder options")]
    Stale { cache: PathBuf, prepared: String, field: String, recorded: String, expected: String },
    #[error("{0}: exists and does not match this source and encoder ({1})\nhint: pass --overwrite to replace it")]
    Exists(PathBuf, String),
    #[error("{0}: {1}")]
    Input(PathBuf, String),
}

/// Options of one cache computation.
#[derive(Clone, Debug)]
pub struct CacheOptions {
    pub image_size: ImageSize,
    pub tap_block: Option<usize>,
    pub dtype: StoreDType,
    /// Frames per forward pass.
    pub batch: usize,
    pub overwrite: bool,
    pub writer: WriterOptions,
}

#[derive(Debug)]
pub enum Outcome {
    Written {
        output: PathBuf,
        frames: usize,
        episodes: usize,
    },
    /// A cache of this source by this encoder exists and was kept.
    UpToDate {
        output: PathBuf,
    },
}

/// How a cache stores its embeddings, read back from its record.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CacheStorage {
    pub dtype: StoreDType,
    /// The image-tower block whose input tokens are cached too (`--tap-block`).
    pub tap_block: Option<usize>,
}

impl CacheStorage {
    /// From a cache's `dmpel.embeddings` record (`path` names the file in errors).
    pub fn from_record(path: &Path, record: &BTreeMap<String, String>) -> Result<CacheStorage, CacheError> {
        let field = |name: &str| -> Result<&str, CacheError> {
            record.get(name).map(String::as_str).ok_or_else(|| {
                CacheError::Format(path.to_path_buf(), format!("{EMBED_RECORD} metadata has no `{name}`"))
            })
        };
        let bad = |name: &str, v: &str, want: &str| {
            CacheError::Format(
                path.to_path_buf(),
                format!("{EMBED_RECORD} metadata: `{name}` is `{v}`, expected {want}"),
            )
        };
        let dtype = match field("dtype")? {
            "f16" => StoreDType::F16,
            "f32" => StoreDType::F32,
            v => return Err(bad("dtype", v, "f16 or f32")),
        };
        let tap_block = match field("tap_block")? {
            "none" => None,
            v => Some(v.parse().map_err(|_| bad("tap_block", v, "a block index or none"))?),
        };
        Ok(CacheStorage { dtype, tap_block })
    }
}

/// An open cache file: its records, and reads of one channel of one episode.
pub struct CacheFile {
    path: PathBuf,
    mmap: Mmap,
    summary: mcap::Summary,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    episodes: Vec<EpisodeInfo>,
    rate_hz: f64,
}

impl CacheFile {
    pub fn open(path: impl AsRef<Path>) -> Result<CacheFile, CacheError> {
        let path = path.as_ref().to_path_buf();
        let fmt = |m: String| CacheError::Format(path.clone(), m);
        let c = Container::map(&path).map_err(|e| match e {
            ContainerError::Io(e) => CacheError::Read(path.clone(), e),
            e => fmt(e.to_string()),
        })?;
        let info = c.record(meta::INFO).map_err(|e| fmt(e.to_string()))?;
        check_format(meta::INFO, info, Some(CACHE_FORMAT), CACHE_FORMAT_VERSION).map_err(|e| fmt(e.to_string()))?;
        let rate_hz: f64 = info
            .get("control_rate_hz")
            .and_then(|r| r.parse().ok())
            .filter(|r: &f64| *r > 0.0)
            .ok_or_else(|| fmt("control_rate_hz missing or not a positive number".into()))?;
        let episodes: Vec<EpisodeInfo> = c
            .metadata
            .get(meta::EPISODES)
            .and_then(|m| m.get("json"))
            .ok_or_else(|| fmt(format!("missing metadata record `{}`", meta::EPISODES)))
            .and_then(|j| serde_json::from_str(j).map_err(|e| fmt(format!("`{}`: {e}", meta::EPISODES))))?;
        c.record(EMBED_RECORD).map_err(|e| fmt(e.to_string()))?;
        let Container { bytes: mmap, summary, metadata } = c;
        Ok(CacheFile { path, mmap, summary, metadata, episodes, rate_hz })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `dmpel.embeddings` record: encoder identity, preprocessing, source.
    pub fn record(&self) -> &BTreeMap<String, String> {
        &self.metadata[EMBED_RECORD]
    }

    /// The recorded storage type and tap block ([`EncoderIdentity::record`]'s `dtype` and
    /// `tap_block`), typed: a missing or unknown value is an error naming the file and field.
    pub fn storage(&self) -> Result<CacheStorage, CacheError> {
        CacheStorage::from_record(&self.path, self.record())
    }

    pub fn metadata(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata.get(name)
    }

    pub fn episodes(&self) -> &[EpisodeInfo] {
        &self.episodes
    }

    pub fn topics(&self) -> Vec<&str> {
        let mut t: Vec<&str> = self.summary.channels.values().map(|c| c.topic.as_str()).collect();
        t.sort();
        t
    }

    /// One channel of one episode as f32: (shape, values), shape = (messages, *row).
    /// Camera and tap channels have one message per step; the instruction one.
    pub fn read(&self, ep: usize, topic: &str) -> Result<(Vec<usize>, Vec<f32>), CacheError> {
        let fmt = |m: String| CacheError::Format(self.path.clone(), m);
        let info = self.episodes.get(ep).ok_or_else(|| fmt(format!("episode {ep} out of range")))?;
        let ch = self
            .summary
            .channels
            .values()
            .find(|c| c.topic == topic)
            .ok_or_else(|| fmt(format!("no channel {topic}; the cache has: {}", self.topics().join(", "))))?;
        let kind = ch
            .schema
            .as_ref()
            .and_then(|s| MessageKind::from_schema_name(&s.name))
            .filter(|k| matches!(k, MessageKind::Float16Array | MessageKind::Array(DType::Float32)))
            .ok_or_else(|| fmt(format!("{topic}: not a Float16Array or Float32Array channel")))?;
        let end = if info.num_steps == 0 {
            info.start_ns
        } else {
            step_time_ns(info.start_ns, info.num_steps - 1, self.rate_hz)
        };
        let mut chunks: Vec<_> = self
            .summary
            .chunk_indexes
            .iter()
            .filter(|c| c.message_start_time <= end && c.message_end_time >= info.start_ns)
            .filter(|c| c.message_index_offsets.contains_key(&ch.id))
            .collect();
        chunks.sort_by_key(|c| c.chunk_start_offset);
        let mut rows: Vec<(u64, Vec<usize>, Vec<f32>)> = Vec::new();
        for c in chunks {
            for m in self.summary.stream_chunk(&self.mmap, c).map_err(|e| fmt(e.to_string()))? {
                let m = m.map_err(|e| fmt(e.to_string()))?;
                if m.channel.id != ch.id || m.log_time < info.start_ns || m.log_time > end {
                    continue;
                }
                let step = msgs::decode_step(kind, &m.data).map_err(|e| fmt(format!("{topic}: {e}")))?;
                let vals: Vec<f32> = match kind {
                    MessageKind::Float16Array => step
                        .data
                        .chunks_exact(2)
                        .map(|b| f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32())
                        .collect(),
                    _ => step.data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
                };
                rows.push((m.log_time, step.shape, vals));
            }
        }
        rows.sort_by_key(|r| r.0);
        let row_shape = rows.first().map(|r| r.1.clone()).unwrap_or_default();
        if let Some(r) = rows.iter().find(|r| r.1 != row_shape) {
            return Err(fmt(format!("{topic}: rows of shapes {:?} and {:?}", row_shape, r.1)));
        }
        let mut shape = vec![rows.len()];
        shape.extend(row_shape);
        Ok((shape, rows.into_iter().flat_map(|r| r.2).collect()))
    }
}

/// Opens `cache` and checks that it was computed from `prepared` (same SHA-256) by the
/// encoder `identity`. A cache that fails is stale and must not be used.
pub fn check_cache(prepared: &Path, cache: &Path, identity: &EncoderIdentity) -> Result<CacheFile, CacheError> {
    let sha = crate::hash::sha256_file(prepared).map_err(|e| CacheError::Read(prepared.into(), e))?;
    check_cache_sha(prepared, &sha, cache, identity)
}

fn check_cache_sha(
    prepared: &Path,
    sha: &str,
    cache: &Path,
    identity: &EncoderIdentity,
) -> Result<CacheFile, CacheError> {
    let f = CacheFile::open(cache)?;
    let mut want = identity.record();
    want.insert("source_sha256".into(), sha.to_string());
    let got = f.record();
    for (field, expected) in want {
        let recorded = got.get(&field).cloned().unwrap_or_else(|| "(missing)".into());
        if recorded != expected {
            return Err(CacheError::Stale {
                cache: cache.into(),
                prepared: prepared.display().to_string(),
                field,
                recorded,
                expected,
            });
        }
    }
    Ok(f)
}

/// Computes the cache of one prepared file into `out_dir` (or replaces nothing and
/// returns `UpToDate` when a valid one is there). `progress` receives frames done.
pub fn cache_file(
    prepared: &Path,
    out_dir: &Path,
    encoder: &Encoder,
    opts: &CacheOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Outcome, CacheError> {
    let file = PreparedFile::open(prepared)?;
    let identity = encoder.identity(opts.image_size, opts.tap_block, opts.dtype);
    let output = out_dir.join(cache_name(prepared));
    let sha = crate::hash::sha256_file(prepared).map_err(|e| CacheError::Read(prepared.into(), e))?;
    let cameras: Vec<KeySpec> = file.keys().iter().filter(|k| k.message_kind().is_camera()).cloned().collect();
    let frames_total: usize = file.episodes().iter().map(|e| e.num_steps).sum::<usize>() * cameras.len();
    if output.exists() {
        match check_cache_sha(prepared, &sha, &output, &identity) {
            Ok(_) if !opts.overwrite => {
                progress(frames_total as u64);
                return Ok(Outcome::UpToDate { output });
            }
            Ok(_) => {}
            Err(e) if !opts.overwrite => {
                let why = match e {
                    CacheError::Stale { field, .. } => format!("{field} differs"),
                    other => other.to_string(),
                };
                return Err(CacheError::Exists(output, why));
            }
            Err(_) => {}
        }
    }
    let layers = encoder.config.vision_config.num_hidden_layers;
    if let Some(b) = opts.tap_block.filter(|&b| b >= layers) {
        return Err(CacheError::Input(
            prepared.into(),
            format!("--tap-block {b}: the image tower has blocks 0..{}", layers - 1),
        ));
    }
    let convention = file.info().get("image_convention").cloned().unwrap_or_default();
    let flip = Flip::for_convention(&convention).ok_or_else(|| {
        CacheError::Input(prepared.into(), format!("image_convention `{convention}` is neither opengl nor opencv"))
    })?;
    let vc = &encoder.config.vision_config;
    let pre: Vec<Preprocess> = cameras
        .iter()
        .map(|c| {
            let frame = (c.shape[0], c.shape[1]);
            Preprocess::new(opts.image_size, flip, frame, vc.image_size, vc.patch_size)
                .map_err(|m| CacheError::Input(prepared.into(), format!("{}: {m}", c.key)))
        })
        .collect::<Result<_, _>>()?;
    let (ids, text) = encoder.embed_text(file.instruction())?;

    let werr = |e: String| CacheError::Write(output.clone(), e);
    let tmp = crate::atomic::temp_file(out_dir, ".dmpel-cache-", ".mcap.tmp").map_err(|e| werr(e.to_string()))?;
    let (tmp_file, tmp_path) = tmp.into_parts();
    let mut w = CacheWriter::new(
        BufWriter::with_capacity(1 << 20, tmp_file),
        &cameras,
        opts,
        encoder.config.vision_config.readout,
    )
    .map_err(|e| werr(e.to_string()))?;
    let rate = file.rate_hz();
    let episodes = file.episodes().to_vec();
    let cam_keys: Vec<&str> = cameras.iter().map(|c| c.key.as_str()).collect();
    // Two stages: a thread decodes and preprocesses episodes (frames in parallel), this
    // one runs the encoder and writes. At most one episode waits between them.
    let frames = std::thread::scope(|scope| -> Result<usize, CacheError> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Vec<Vec<f32>>, CacheError>>(1);
        let (file, pre, cam_keys, episodes) = (&file, &pre, &cam_keys, &episodes);
        scope.spawn(move || {
            for ep in 0..episodes.len() {
                let r = file.read_episode(ep, cam_keys).map_err(CacheError::from).map(|arrays| {
                    use rayon::prelude::*;
                    arrays
                        .par_iter()
                        .zip(pre.par_iter())
                        .map(|(a, p)| {
                            let rb = a.data.len().checked_div(a.shape[0]).unwrap_or(0);
                            let mut out = Vec::with_capacity(a.shape[0] * 3 * p.side * p.side);
                            for row in a.data.chunks_exact(rb.max(1)) {
                                p.frame_into(row, &mut out);
                            }
                            out
                        })
                        .collect()
                });
                let failed = r.is_err();
                if tx.send(r).is_err() || failed {
                    break;
                }
            }
        });
        let mut frames = 0;
        for (info, pixels) in episodes.iter().zip(rx) {
            let pixels = pixels?;
            w.instruction(info.start_ns, &text).map_err(|e| werr(e.to_string()))?;
            for (c, (px, p)) in pixels.iter().zip(pre.iter()).enumerate() {
                let per = 3 * p.side * p.side;
                let n = info.num_steps;
                for b0 in (0..n).step_by(opts.batch.max(1)) {
                    let b = (n - b0).min(opts.batch.max(1));
                    let x = Tensor::from_slice(&px[b0 * per..(b0 + b) * per], (b, 3, p.side, p.side), &Device::Cpu)
                        .and_then(|t| t.to_device(&encoder.device))
                        .map_err(EmbedError::from)?;
                    let out = encoder.vision.forward(&x, opts.tap_block).map_err(EmbedError::from)?;
                    let pooled = out
                        .pooled
                        .to_device(&Device::Cpu)
                        .and_then(|t| t.to_vec2::<f32>())
                        .map_err(EmbedError::from)?;
                    let tap = match out.tap {
                        Some(t) => {
                            Some(t.to_device(&Device::Cpu).and_then(|t| t.to_vec3::<f32>()).map_err(EmbedError::from)?)
                        }
                        None => None,
                    };
                    for (i, v) in pooled.iter().enumerate() {
                        let t = step_time_ns(info.start_ns, b0 + i, rate);
                        w.embedding(c, t, v).map_err(|e| werr(e.to_string()))?;
                    }
                    if let Some(tap) = &tap {
                        for (i, tokens) in tap.iter().enumerate() {
                            let t = step_time_ns(info.start_ns, b0 + i, rate);
                            w.tap(c, t, tokens).map_err(|e| werr(e.to_string()))?;
                        }
                    }
                    frames += b;
                    progress(b as u64);
                }
                w.flush().map_err(|e| werr(e.to_string()))?;
            }
        }
        Ok(frames)
    })?;
    let source_file = prepared.file_name().and_then(|s| s.to_str()).unwrap_or("").to_string();
    let mut record = identity.record();
    record.extend([
        ("source_file".to_string(), source_file.clone()),
        ("source_sha256".to_string(), sha.clone()),
        ("image_flip".to_string(), flip.name().to_string()),
        ("image_convention".to_string(), convention.clone()),
        ("image_input".to_string(), pre.first().map(|p| format!("{0}x{0}", p.side)).unwrap_or_default()),
        (
            "image_resample".to_string(),
            match opts.image_size {
                ImageSize::Native => {
                    "none; position embeddings resampled bicubic (torch, a=-0.75, align_corners=false)".into()
                }
                ImageSize::Train => "PIL bicubic (a=-0.5), shortest side then centre crop".into(),
            },
        ),
        ("image_mean".to_string(), format!("{:?}", super::preprocess::CLIP_MEAN)),
        ("image_std".to_string(), format!("{:?}", super::preprocess::CLIP_STD)),
        ("image_embedding".to_string(), image_embedding(encoder.config.vision_config.readout)),
        ("text_embedding".to_string(), TEXT_EMBEDDING.into()),
        ("instruction".to_string(), file.instruction().to_string()),
        ("instruction_tokens".to_string(), serde_json::to_string(&ids).unwrap_or_default()),
        ("tool".to_string(), TOOL.to_string()),
    ]);
    let info = BTreeMap::from([
        ("format".to_string(), CACHE_FORMAT.to_string()),
        ("format_version".to_string(), CACHE_FORMAT_VERSION.to_string()),
        ("tool".to_string(), TOOL.to_string()),
        ("control_rate_hz".to_string(), format!("{rate}")),
        ("source_file".to_string(), source_file),
        ("source_sha256".to_string(), sha),
        ("num_episodes".to_string(), episodes.len().to_string()),
        ("num_steps".to_string(), episodes.iter().map(|e| e.num_steps).sum::<usize>().to_string()),
    ]);
    let episodes_json = serde_json::to_string(&episodes).unwrap_or_default();
    let mut bw = w.finish(info, record, episodes_json).map_err(|e| werr(e.to_string()))?;
    bw.flush().map_err(|e| werr(e.to_string()))?;
    let f = bw.into_inner().map_err(|e| werr(e.to_string()))?;
    f.sync_all().map_err(|e| werr(e.to_string()))?;
    // The file (and its lock) stays open until the rename is done.
    tmp_path.persist(&output).map_err(|e| werr(e.error.to_string()))?;
    drop(f);
    Ok(Outcome::Written { output, frames, episodes: episodes.len() })
}

/// Writes a cache's channels and records.
struct CacheWriter<W: Write + Seek> {
    mcap: mcap::Writer<W>,
    embed: Vec<u16>,
    tap: Vec<u16>,
    instruction: u16,
    frame_ids: Vec<String>,
    dtype: StoreDType,
    sequence: u32,
}

impl<W: Write + Seek> CacheWriter<W> {
    fn new(w: W, cameras: &[KeySpec], opts: &CacheOptions, readout: Readout) -> Result<Self, mcap::McapError> {
        let mut mcap = crate::format::container::write_options(
            opts.writer.compression.mcap(),
            opts.writer.chunk_size,
            Some(opts.writer.compression_threads),
        )
        .create(w)?;
        let kind = match opts.dtype {
            StoreDType::F16 => MessageKind::Float16Array,
            StoreDType::F32 => MessageKind::Array(DType::Float32),
        };
        let sid = mcap.add_schema(&kind.schema_name(), SCHEMA_ENCODING, kind.schema_text().as_bytes())?;
        let md = |pairs: &[(&str, String)]| -> BTreeMap<String, String> {
            pairs.iter().map(|(k, v)| (k.to_string(), v.clone())).collect()
        };
        let dt = opts.dtype.name().to_string();
        let instruction = mcap.add_channel(
            sid,
            INSTRUCTION_TOPIC,
            MESSAGE_ENCODING,
            &md(&[("embedding", TEXT_EMBEDDING.into()), ("dtype", dt.clone())]),
        )?;
        let mut embed = Vec::new();
        let mut tap = Vec::new();
        for c in cameras {
            let src = ("source_topic", c.topic.clone());
            embed.push(mcap.add_channel(
                sid,
                &embed_topic(c),
                MESSAGE_ENCODING,
                &md(&[src.clone(), ("embedding", image_embedding(readout)), ("dtype", dt.clone())]),
            )?);
            if let Some(b) = opts.tap_block {
                let what = format!("tokens entering vision_model.encoder.layers.{b} (class token first)");
                tap.push(mcap.add_channel(
                    sid,
                    &tap_topic(c),
                    MESSAGE_ENCODING,
                    &md(&[src, ("embedding", what), ("dtype", dt.clone())]),
                )?);
            }
        }
        let frame_ids = cameras.iter().map(|c| c.frame_id().to_string()).collect();
        Ok(CacheWriter { mcap, embed, tap, instruction, frame_ids, dtype: opts.dtype, sequence: 0 })
    }

    fn message(
        &mut self,
        channel: u16,
        time: u64,
        frame_id: &str,
        shape: &[usize],
        vals: &[f32],
    ) -> Result<(), mcap::McapError> {
        let data = match self.dtype {
            StoreDType::F16 => {
                let bits: Vec<u8> = vals.iter().flat_map(|&v| f16::from_f32(v).to_bits().to_le_bytes()).collect();
                msgs::encode_f16_array(time, frame_id, shape, &bits)
            }
            StoreDType::F32 => {
                let le: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
                msgs::encode_array_in_frame(time, frame_id, DType::Float32, shape, &le)
            }
        };
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time: time,
            publish_time: time,
        };
        self.mcap.write_to_known_channel(&header, &data)
    }

    fn instruction(&mut self, time: u64, vals: &[f32]) -> Result<(), mcap::McapError> {
        self.message(self.instruction, time, "", &[vals.len()], vals)
    }

    fn embedding(&mut self, camera: usize, time: u64, vals: &[f32]) -> Result<(), mcap::McapError> {
        let fid = self.frame_ids[camera].clone();
        self.message(self.embed[camera], time, &fid, &[vals.len()], vals)
    }

    fn tap(&mut self, camera: usize, time: u64, tokens: &[Vec<f32>]) -> Result<(), mcap::McapError> {
        let fid = self.frame_ids[camera].clone();
        let d = tokens.first().map(Vec::len).unwrap_or(0);
        let flat: Vec<f32> = tokens.iter().flatten().copied().collect();
        self.message(self.tap[camera], time, &fid, &[tokens.len(), d], &flat)
    }

    /// Ends the current chunk, so each camera of each episode has chunks of its own.
    fn flush(&mut self) -> Result<(), mcap::McapError> {
        self.mcap.flush()
    }

    fn finish(
        mut self,
        info: BTreeMap<String, String>,
        record: BTreeMap<String, String>,
        episodes_json: String,
    ) -> Result<W, mcap::McapError> {
        let records = [
            (meta::INFO.to_string(), info),
            (EMBED_RECORD.to_string(), record),
            (meta::EPISODES.to_string(), BTreeMap::from([("json".to_string(), episodes_json)])),
        ];
        for (name, metadata) in records {
            self.mcap.write_metadata(&Metadata { name, metadata })?;
        }
        self.mcap.finish()?;
        Ok(self.mcap.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(pairs: &[(&str, &str)]) -> BTreeMap<String, String> {
        pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
    }

    /// The recorded storage reads back typed; a missing or unknown field is an error
    /// naming the file and the field (never a silent f16).
    #[test]
    fn storage_reads_the_record_and_names_bad_fields() {
        let p = Path::new("caches/task.clip.mcap");
        let ok = |pairs: &[(&str, &str)]| CacheStorage::from_record(p, &record(pairs)).expect("valid record");
        assert_eq!(
            ok(&[("dtype", "f32"), ("tap_block", "none")]),
            CacheStorage { dtype: StoreDType::F32, tap_block: None }
        );
        assert_eq!(
            ok(&[("dtype", "f16"), ("tap_block", "3")]),
            CacheStorage { dtype: StoreDType::F16, tap_block: Some(3) }
        );
        for (pairs, field) in [
            (&[("tap_block", "none")][..], "`dtype`"),
            (&[("dtype", "bf16"), ("tap_block", "none")][..], "`dtype` is `bf16`"),
            (&[("dtype", "f16")][..], "`tap_block`"),
            (&[("dtype", "f16"), ("tap_block", "two")][..], "`tap_block` is `two`"),
        ] {
            let e = CacheStorage::from_record(p, &record(pairs)).expect_err("invalid record").to_string();
            assert!(e.contains("caches/task.clip.mcap") && e.contains(field), "{e}");
        }
    }
}
