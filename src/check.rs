//! `inspect` and `validate` for prepared files: a summary of what a file holds, and a
//! full check of its structure and content.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::format::msgs::{MessageKind, MESSAGE_ENCODING, SCHEMA_ENCODING};
use crate::format::reader::PreparedFile;
use crate::format::{step_time_ns, EPISODE_TOPIC, PROFILE};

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
