//! Writes a prepared file: episodes in order on the timeline, low-dimensional channels
//! together in their own chunks and each camera in its own, so a reader can fetch one
//! episode, or one channel, without decompressing the rest.

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use mcap::records::Metadata;

use super::attrs::{self, AttrMap};
use super::dtype::Array;
use super::msgs::{self, EpisodeMarker, MessageKind, MESSAGE_ENCODING, SCHEMA_ENCODING};
use super::{meta, next_episode_start_ns, step_time_ns, EpisodeInfo, KeySpec, EPISODE_TOPIC, TOOL};

/// Chunk compression.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Compression {
    Zstd,
    Lz4,
    None,
}

impl Compression {
    /// The mcap crate's value (None: uncompressed chunks).
    pub fn mcap(self) -> Option<mcap::Compression> {
        match self {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        }
    }
}

#[derive(Clone, Debug)]
pub struct WriterOptions {
    pub compression: Compression,
    /// Target uncompressed chunk size in bytes.
    pub chunk_size: u64,
    /// Threads for zstd (0: single-threaded in the caller's thread).
    pub compression_threads: u32,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions { compression: Compression::Zstd, chunk_size: 4 << 20, compression_threads: 0 }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("mcap: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("{key}: {msg}")]
    Data { key: String, msg: String },
}

/// One key's steps for `write_rows`.
pub enum Rows<'a> {
    /// (steps, *row shape), fixed-size rows.
    Array(&'a Array),
    /// One encoded image per step (keys with `compressed`).
    Encoded(&'a [Vec<u8>]),
}

impl Rows<'_> {
    fn steps(&self) -> usize {
        match self {
            Rows::Array(a) => a.shape.first().copied().unwrap_or(0),
            Rows::Encoded(v) => v.len(),
        }
    }

    fn row(&self, i: usize, row_bytes: usize) -> &[u8] {
        match self {
            Rows::Array(a) => &a.data[i * row_bytes..(i + 1) * row_bytes],
            Rows::Encoded(v) => &v[i],
        }
    }
}

/// Writes one prepared file. Call `write_episode` per episode, then `finish`.
pub struct PreparedWriter<W: Write + Seek> {
    mcap: mcap::Writer<W>,
    keys: Vec<KeySpec>,
    channels: Vec<u16>,
    joint_names: Vec<Vec<String>>,
    episode_channel: u16,
    rate_hz: f64,
    next_start_ns: u64,
    episodes: Vec<EpisodeInfo>,
    sequence: u32,
}

impl<W: Write + Seek> PreparedWriter<W> {
    pub fn new(
        w: W,
        keys: Vec<KeySpec>,
        rate_hz: f64,
        image_convention: &str,
        opts: &WriterOptions,
    ) -> Result<Self, WriteError> {
        let mut mcap =
            super::container::write_options(opts.compression.mcap(), opts.chunk_size, Some(opts.compression_threads))
                .create(w)?;
        let mut schemas: BTreeMap<String, u16> = BTreeMap::new();
        let mut schema_id = |mcap: &mut mcap::Writer<W>, kind: MessageKind| -> Result<u16, WriteError> {
            let name = kind.schema_name();
            if let Some(&id) = schemas.get(&name) {
                return Ok(id);
            }
            let id = mcap.add_schema(&name, SCHEMA_ENCODING, kind.schema_text().as_bytes())?;
            schemas.insert(name, id);
            Ok(id)
        };
        let sid = schema_id(&mut mcap, MessageKind::Episode)?;
        let episode_channel = mcap.add_channel(sid, EPISODE_TOPIC, MESSAGE_ENCODING, &BTreeMap::new())?;
        let mut channels = Vec::with_capacity(keys.len());
        let mut joint_names = Vec::with_capacity(keys.len());
        for k in &keys {
            let kind = k.message_kind();
            let sid = schema_id(&mut mcap, kind)?;
            let mut md = BTreeMap::new();
            md.insert("source_key".to_string(), k.key.clone());
            md.insert("dtype".to_string(), k.dtype.name().to_string());
            md.insert("shape".to_string(), serde_json::to_string(&k.shape).unwrap_or_default());
            if kind.is_camera() {
                md.insert("image_convention".to_string(), image_convention.to_string());
            }
            channels.push(mcap.add_channel(sid, &k.topic, MESSAGE_ENCODING, &md)?);
            joint_names.push(super::joint_names(&k.key, k.shape.first().copied().unwrap_or(0)).unwrap_or_default());
        }
        Ok(PreparedWriter {
            mcap,
            keys,
            channels,
            joint_names,
            episode_channel,
            rate_hz,
            next_start_ns: 0,
            episodes: Vec::new(),
            sequence: 0,
        })
    }

    fn message(&mut self, channel_id: u16, time: u64, data: &[u8]) -> Result<(), WriteError> {
        self.sequence = self.sequence.wrapping_add(1);
        let header =
            mcap::records::MessageHeader { channel_id, sequence: self.sequence, log_time: time, publish_time: time };
        self.mcap.write_to_known_channel(&header, data)?;
        Ok(())
    }

    fn encode(&self, k: usize, time: u64, row: &[u8]) -> Vec<u8> {
        let spec = &self.keys[k];
        match spec.message_kind() {
            MessageKind::Image => {
                msgs::encode_image(time, spec.frame_id(), spec.shape[0] as u32, spec.shape[1] as u32, row)
            }
            MessageKind::CompressedImage => {
                let format = msgs::image_format(row).unwrap_or("unknown");
                msgs::encode_compressed_image(time, spec.frame_id(), format, row)
            }
            MessageKind::JointState => {
                let names: Vec<&str> = self.joint_names[k].iter().map(String::as_str).collect();
                msgs::encode_joint_state(time, &names, row)
            }
            _ => msgs::encode_array(time, spec.dtype, &spec.shape, row),
        }
    }

    /// Writes one episode; `arrays[i]` holds key `i` with shape (steps, *row shape).
    pub fn write_episode(&mut self, name: &str, attributes: &AttrMap, arrays: &[Array]) -> Result<(), WriteError> {
        let rows: Vec<Rows> = arrays.iter().map(Rows::Array).collect();
        self.write_rows(name, attributes, &rows)
    }

    /// Writes one episode; `rows[i]` holds key `i`: an array of shape (steps, *row shape),
    /// or for a `compressed` key one encoded image (PNG, JPEG, WebP) per step.
    pub fn write_rows(&mut self, name: &str, attributes: &AttrMap, rows: &[Rows]) -> Result<(), WriteError> {
        let steps = rows.first().map(Rows::steps).unwrap_or(0);
        if rows.len() != self.keys.len() {
            return Err(WriteError::Data {
                key: name.into(),
                msg: format!("{} arrays for {} keys", rows.len(), self.keys.len()),
            });
        }
        for (spec, r) in self.keys.iter().zip(rows) {
            let key = || format!("{name}/{}", spec.key);
            match r {
                Rows::Array(a) => {
                    let mut want = vec![steps];
                    want.extend_from_slice(&spec.shape);
                    if spec.compressed
                        || a.dtype != spec.dtype
                        || a.shape != want
                        || a.data.len() != steps * spec.row_bytes()
                    {
                        return Err(WriteError::Data {
                            key: key(),
                            msg: format!("expected {} {:?}, got {} {:?}", spec.dtype, want, a.dtype, a.shape),
                        });
                    }
                }
                Rows::Encoded(v) => {
                    if !spec.compressed || v.len() != steps {
                        return Err(WriteError::Data {
                            key: key(),
                            msg: format!(
                                "{} encoded images for {steps} steps of a compressed={} key",
                                v.len(),
                                spec.compressed
                            ),
                        });
                    }
                    if let Some(i) = v.iter().position(|b| msgs::image_format(b).is_none()) {
                        return Err(WriteError::Data {
                            key: key(),
                            msg: format!("step {i}: bytes are neither PNG, JPEG nor WebP"),
                        });
                    }
                }
            }
        }
        let start = self.next_start_ns;
        let index = self.episodes.len();
        let marker = EpisodeMarker {
            index: index as u32,
            name: name.to_string(),
            num_steps: steps as u32,
            attributes: attrs::to_json(attributes),
        };
        let msg = msgs::encode_episode(start, &marker);
        self.message(self.episode_channel, start, &msg)?;
        // Low-dimensional channels interleaved by step, in chunks of their own.
        let low: Vec<usize> = (0..self.keys.len()).filter(|&k| self.keys[k].is_low_dim()).collect();
        for i in 0..steps {
            let t = step_time_ns(start, i, self.rate_hz);
            for &k in &low {
                let m = self.encode(k, t, rows[k].row(i, self.keys[k].row_bytes()));
                self.message(self.channels[k], t, &m)?;
            }
        }
        self.mcap.flush()?;
        // Then each camera, in chunks of its own.
        let cams: Vec<usize> = (0..self.keys.len()).filter(|&k| !self.keys[k].is_low_dim()).collect();
        for k in cams {
            let rb = self.keys[k].row_bytes();
            for i in 0..steps {
                let t = step_time_ns(start, i, self.rate_hz);
                let m = self.encode(k, t, rows[k].row(i, rb));
                self.message(self.channels[k], t, &m)?;
            }
            self.mcap.flush()?;
        }
        self.episodes.push(EpisodeInfo { index, name: name.to_string(), start_ns: start, num_steps: steps });
        self.next_start_ns = next_episode_start_ns(start, steps, self.rate_hz);
        Ok(())
    }

    pub fn episodes(&self) -> &[EpisodeInfo] {
        &self.episodes
    }

    /// Writes the metadata records and the summary; returns the inner writer.
    /// `info` is completed with the format's own fields.
    pub fn finish(
        mut self,
        mut info: BTreeMap<String, String>,
        extra: Vec<(String, BTreeMap<String, String>)>,
    ) -> Result<W, WriteError> {
        info.insert("format".into(), "dmpel.episodes".into());
        info.insert("format_version".into(), super::FORMAT_VERSION.into());
        info.insert("tool".into(), TOOL.into());
        info.insert("control_rate_hz".into(), format!("{}", self.rate_hz));
        info.insert("num_episodes".into(), self.episodes.len().to_string());
        info.insert("num_steps".into(), self.episodes.iter().map(|e| e.num_steps).sum::<usize>().to_string());
        let json = |v: String| BTreeMap::from([("json".to_string(), v)]);
        let mut records = vec![
            (meta::INFO.to_string(), info),
            (meta::KEYS.to_string(), json(serde_json::to_string(&self.keys).unwrap_or_default())),
            (meta::EPISODES.to_string(), json(serde_json::to_string(&self.episodes).unwrap_or_default())),
        ];
        records.extend(extra);
        for (name, metadata) in records {
            self.mcap.write_metadata(&Metadata { name, metadata })?;
        }
        self.mcap.finish()?;
        Ok(self.mcap.into_inner())
    }
}
