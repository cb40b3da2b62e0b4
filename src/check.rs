//! `inspect` and `validate` for prepared files: a summary of what a file holds, and a
//! full check of its structure and content.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::convert::SourceFormat;
use crate::format::msgs::{MessageKind, MESSAGE_ENCODING, SCHEMA_ENCODING};
use crate::format::reader::PreparedFile;
use crate::format::{meta, step_time_ns, EPISODE_TOPIC, PROFILE};
use crate::libero::{Extra, ExtraKind, LIBERO_KEYS};

#[derive(Debug, Serialize)]
pub struct ChannelSummary {
    pub topic: String,
    pub schema: String,
    pub source_key: String,
    pub dtype: String,
    pub shape: Vec<usize>,
    pub messages: u64,
}

/// Chunks that hold the same set of channels.
#[derive(Debug, Serialize)]
pub struct ChunkGroup {
    pub topics: Vec<String>,
    pub chunks: usize,
    pub uncompressed_bytes: u64,
    pub compressed_bytes: u64,
}

/// Something a LIBERO-layout source held that LIBERO itself does not write, and where
/// the prepared file keeps it. Per-demo paths read `data/demo_*/...`.
#[derive(Debug, Serialize)]
pub struct KeptKey {
    pub path: String,
    /// `channel <topic>`, `dataset in hdf5.extra` or `group in hdf5.extra`.
    pub kept_as: String,
    /// Attribute names it carries (kept in `hdf5.extra`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub attributes: Vec<String>,
}

#[derive(Debug, Serialize)]
pub struct Inspection {
    pub file: String,
    pub task: String,
    pub language_instruction: String,
    pub source_file: String,
    pub episodes: usize,
    pub frames: usize,
    pub control_rate_hz: f64,
    pub channels: Vec<ChannelSummary>,
    pub chunk_groups: Vec<ChunkGroup>,
    pub compression: String,
    pub file_bytes: u64,
    pub uncompressed_bytes: u64,
    pub compressed_bytes: u64,
    pub compression_ratio: f64,
    /// LIBERO sources: keys kept that LIBERO does not write (robomimic filter keys, added groups).
    pub kept_beyond_libero: Vec<KeptKey>,
}

/// `data/demo_12/obs/x` → `data/demo_*/obs/x`.
fn demo_pattern(path: &str) -> String {
    let mut parts: Vec<&str> = path.split('/').collect();
    if parts.len() > 1 && parts[0] == "data" && parts[1].strip_prefix("demo_").is_some_and(|n| n.parse::<u64>().is_ok())
    {
        parts[1] = "demo_*";
    }
    parts.join("/")
}

fn kept_beyond_libero(f: &PreparedFile) -> Vec<KeptKey> {
    if f.info().get("source_format").map(String::as_str) != Some(SourceFormat::LiberoHdf5.name()) {
        return Vec::new();
    }
    let mut kept: BTreeMap<String, KeptKey> = BTreeMap::new();
    for k in f.keys().iter().filter(|k| !LIBERO_KEYS.contains(&k.key.as_str())) {
        let path = format!("data/demo_*/{}", k.key);
        kept.insert(path.clone(), KeptKey { path, kept_as: format!("channel {}", k.topic), attributes: Vec::new() });
    }
    for (path, v) in f.metadata(meta::HDF5_EXTRA).into_iter().flatten() {
        let Ok(x) = serde_json::from_str::<Extra>(v) else { continue };
        let path = demo_pattern(path);
        let kept_as = match (x.kind, &x.value) {
            (ExtraKind::Group, _) => "group in hdf5.extra".to_string(),
            (ExtraKind::Dataset, Some(_)) => "dataset in hdf5.extra".to_string(),
            (ExtraKind::Dataset, None) => {
                let key = path.strip_prefix("data/demo_*/").unwrap_or(&path);
                f.keys().iter().find(|k| k.key == key).map_or("channel".into(), |k| format!("channel {}", k.topic))
            }
        };
        let e = kept.entry(path.clone()).or_insert(KeptKey { path, kept_as, attributes: Vec::new() });
        for a in x.attrs.keys() {
            if !e.attributes.contains(a) {
                e.attributes.push(a.clone());
            }
        }
        e.attributes.sort();
    }
    kept.into_values().collect()
}

pub fn inspect(f: &PreparedFile) -> Inspection {
    let s = f.summary();
    let counts = s.stats.as_ref().map(|st| st.channel_message_counts.clone()).unwrap_or_default();
    let mut channels: Vec<ChannelSummary> = s
        .channels
        .values()
        .map(|c| {
            let md = &c.metadata;
            ChannelSummary {
                topic: c.topic.clone(),
                schema: c.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default(),
                source_key: md.get("source_key").cloned().unwrap_or_default(),
                dtype: md.get("dtype").cloned().unwrap_or_default(),
                shape: md.get("shape").and_then(|s| serde_json::from_str(s).ok()).unwrap_or_default(),
                messages: counts.get(&c.id).copied().unwrap_or(0),
            }
        })
        .collect();
    channels.sort_by(|a, b| a.topic.cmp(&b.topic));
    let topic_of: BTreeMap<u16, String> = s.channels.values().map(|c| (c.id, c.topic.clone())).collect();
    let mut groups: BTreeMap<Vec<String>, ChunkGroup> = BTreeMap::new();
    let mut compressions: Vec<String> = Vec::new();
    for c in &s.chunk_indexes {
        let mut topics: Vec<String> =
            c.message_index_offsets.keys().filter_map(|id| topic_of.get(id).cloned()).collect();
        topics.sort();
        let g = groups.entry(topics.clone()).or_insert(ChunkGroup {
            topics,
            chunks: 0,
            uncompressed_bytes: 0,
            compressed_bytes: 0,
        });
        g.chunks += 1;
        g.uncompressed_bytes += c.uncompressed_size;
        g.compressed_bytes += c.compressed_size;
        let name = if c.compression.is_empty() { "none".to_string() } else { c.compression.clone() };
        if !compressions.contains(&name) {
            compressions.push(name);
        }
    }
    let uncompressed: u64 = groups.values().map(|g| g.uncompressed_bytes).sum();
    let compressed: u64 = groups.values().map(|g| g.compressed_bytes).sum();
    let info = f.info();
    let get = |k: &str| info.get(k).cloned().unwrap_or_default();
    Inspection {
        file: f.path().display().to_string(),
        task: get("task"),
        language_instruction: get("language_instruction"),
        source_file: get("source_file"),
        episodes: f.episodes().len(),
        frames: f.episodes().iter().map(|e| e.num_steps).sum(),
        control_rate_hz: f.rate_hz(),
        channels,
        chunk_groups: groups.into_values().collect(),
        compression: compressions.join(","),
        file_bytes: f.bytes().len() as u64,
        uncompressed_bytes: uncompressed,
        compressed_bytes: compressed,
        compression_ratio: if compressed > 0 { uncompressed as f64 / compressed as f64 } else { 1.0 },
        kept_beyond_libero: kept_beyond_libero(f),
    }
}

/// Everything wrong with a prepared file (empty when it is valid), at most `limit` items.
pub fn validate(f: &PreparedFile, limit: usize) -> Vec<String> {
    let mut problems = Vec::new();
    let mut report = |p: String| {
        if problems.len() < limit {
            problems.push(p);
        }
    };
    // Header profile.
    match mcap::read::LinearReader::new(f.bytes()).and_then(|mut r| r.next().ok_or(mcap::McapError::UnexpectedEof)?) {
        Ok(mcap::records::Record::Header(h)) if h.profile == PROFILE => {}
        Ok(mcap::records::Record::Header(h)) => {
            report(format!("header profile is `{}`, expected `{PROFILE}`", h.profile))
        }
        Ok(_) => report("first record is not a header".into()),
        Err(e) => report(format!("cannot read header: {e}")),
    }
    // Every channel: encoding, schema, and the schema text we define for its kind.
    let s = f.summary();
    let mut ids: Vec<u16> = s.channels.keys().copied().collect();
    ids.sort();
    for id in &ids {
        let c = &s.channels[id];
        if c.message_encoding != MESSAGE_ENCODING {
            report(format!("{}: message encoding `{}`, expected `{MESSAGE_ENCODING}`", c.topic, c.message_encoding));
        }
        let Some(schema) = c.schema.as_ref() else {
            report(format!("{}: has no schema", c.topic));
            continue;
        };
        if schema.encoding != SCHEMA_ENCODING {
            report(format!("{}: schema encoding `{}`, expected `{SCHEMA_ENCODING}`", c.topic, schema.encoding));
        }
        let expected = if c.topic == EPISODE_TOPIC {
            Some(MessageKind::Episode)
        } else {
            f.keys().iter().find(|k| k.topic == c.topic).map(|k| k.message_kind())
        };
        match expected {
            None => report(format!("{}: channel is not in the key list", c.topic)),
            Some(kind) => {
                if schema.name != kind.schema_name() {
                    report(format!("{}: schema `{}`, expected `{}`", c.topic, schema.name, kind.schema_name()));
                } else if schema.data.as_ref() != kind.schema_text().as_bytes() {
                    report(format!("{}: schema `{}` differs from its definition", c.topic, schema.name));
                }
            }
        }
    }
    // Episode index: contiguous, on the timeline, with matching markers.
    let mut expected_start = 0u64;
    for (i, e) in f.episodes().iter().enumerate() {
        if e.index != i {
            report(format!("episode index entry {i} says index {}", e.index));
        }
        if e.num_steps == 0 {
            report(format!("episode {i} ({}) is empty", e.name));
        }
        if e.start_ns < expected_start {
            report(format!("episode {i} ({}) starts at {} ns, before the previous one ends", e.name, e.start_ns));
        }
        expected_start = step_time_ns(e.start_ns, e.num_steps, f.rate_hz());
        match f.episode_marker(i) {
            Ok(m) if m.name == e.name && m.num_steps as usize == e.num_steps && m.index as usize == i => {
                if let Err(err) = crate::format::attrs::from_json(&m.attributes) {
                    report(format!("episode {i} ({}): attributes are not typed JSON: {err}", e.name));
                }
            }
            Ok(m) => report(format!(
                "episode {i}: marker says {} with {} steps, index says {} with {}",
                m.name, m.num_steps, e.name, e.num_steps
            )),
            Err(err) => report(err.to_string()),
        }
        // Every channel has exactly one well-formed message per step; values are finite.
        let keys: Vec<&str> = f.keys().iter().map(|k| k.key.as_str()).collect();
        match f.read_episode(i, &keys) {
            Ok(arrays) => {
                for (k, a) in f.keys().iter().zip(&arrays) {
                    if let Some(j) = a.first_non_finite() {
                        let row = k.shape.iter().product::<usize>().max(1);
                        report(format!(
                            "{}: NaN or infinite value at step {} of episode {i} ({})",
                            k.topic,
                            j / row,
                            e.name
                        ));
                    }
                }
            }
            Err(err) => report(err.to_string()),
        }
    }
    // Content beyond LIBERO's layout: typed entries export can write back.
    for (path, v) in f.metadata(meta::HDF5_EXTRA).into_iter().flatten() {
        match serde_json::from_str::<Extra>(v) {
            Ok(x) => {
                let value = x.value.iter().chain(x.attrs.values());
                if let Some(e) = value.filter_map(|a| a.to_array().err()).next() {
                    report(format!("{}: entry `{path}`: {e}", meta::HDF5_EXTRA));
                }
                if let Some(e) = x.value.iter().chain(x.attrs.values()).find_map(|a| match a {
                    crate::format::attrs::Attr::Strings(st) => st.values().err(),
                    _ => None,
                }) {
                    report(format!("{}: entry `{path}`: {e}", meta::HDF5_EXTRA));
                }
            }
            Err(e) => report(format!("{}: entry `{path}` is not a typed entry: {e}", meta::HDF5_EXTRA)),
        }
    }
    // No message outside the episodes.
    let total: u64 = f.episodes().iter().map(|e| e.num_steps as u64).sum();
    if let Some(st) = &s.stats {
        for id in &ids {
            let c = &s.channels[id];
            let n = st.channel_message_counts.get(id).copied().unwrap_or(0);
            let want = if c.topic == EPISODE_TOPIC { f.episodes().len() as u64 } else { total };
            if n != want {
                report(format!("{}: {n} messages, expected {want}", c.topic));
            }
        }
    } else {
        report("summary has no statistics record".into());
    }
    problems
}
