//! The coefficient-replay buffer (METHOD.md §5 step 3–4, §7): (task, router input r,
//! router coefficients c) samples, stored compactly and saved as an MCAP file.
//!
//! Compact layout (the release stores dense fp32 vectors; we fix that, METHOD.md §7):
//! r as IEEE-754 binary16, and of c only the non-zero entries of each sub-module group,
//! as (index u16, value f16) pairs. Per sample, [`ReplayBuffer::payload_bytes`] counts
//!
//! ```text
//! 4 (task) + 2·M (library size per group) + 2·M (non-zeros per group) + 2·input + 4·nnz
//! ```
//!
//! bytes, i.e. about 2·input + 4·M·k with top-k routing, against 4·(input + M·D) dense.
//!
//! Library sizes grow by one expert per task, so a sample keeps the library size of each
//! group at the time it was stored; [`ReplayBuffer::batch`] pads older samples with zeros
//! for experts added later (as [`super::router::pad_coefficients`]), and
//! [`ReplayBuffer::remove_experts`] follows pruning by dropping the pruned experts'
//! entries and renumbering the later ones.
//!
//! On disk (`datasets/FORMAT.md`, "Coefficient-replay buffer"): profile `ros2`, one
//! `dmpel_msgs/msg/CoefficientSample` message (ros2msg schema, CDR) per sample on
//! [`REPLAY_TOPIC`] in zstd chunks, and a `dmpel` metadata record with the dimensions.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;

use candle_core::{Device, Tensor};
use half::f16;
use mcap::records::{MessageHeader, Metadata};

use super::{shape_err, LearnError, Result};
use crate::format::cdr::{CdrError, CdrReader, CdrWriter};
use crate::format::container::{self, Container};
use crate::format::msgs::{MESSAGE_ENCODING, SCHEMA_ENCODING};
use crate::format::TOOL;

/// Topic of the samples.
pub const REPLAY_TOPIC: &str = "/replay/sample";
/// Schema name of a sample.
pub const SAMPLE_SCHEMA: &str = "dmpel_msgs/msg/CoefficientSample";
/// `format` value of the `dmpel` metadata record.
pub const REPLAY_FORMAT: &str = "dmpel.replay";
/// Layout version; readers refuse another major version.
pub const REPLAY_FORMAT_VERSION: &str = "1";

/// The ros2msg definition embedded as the sample channel's schema.
pub const SAMPLE_DEF: &str = "# One sample of the coefficient-replay buffer: a router input r and the router's
# top-k coefficients c for it, stored compactly. ros2msg has no float16 primitive,
# so the *_f16 fields hold IEEE-754 binary16 bit patterns (numpy: .view(np.float16)).
# task index, 0-based in training order
uint32 task
# M, the number of sub-modules (groups of coefficients)
uint16 groups
# library size of each group when the sample was stored (length M)
uint16[] experts
# r, length = the buffer's input_dim (metadata record dmpel)
uint16[] router_input_f16
# number of stored (non-zero) coefficients of each group (length M)
uint16[] counts
# expert index inside its group, ascending within a group; groups in order
uint16[] index
# coefficient values, in the order of index
uint16[] value_f16
";

/// One stored sample.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplaySample {
    pub task: u32,
    /// Library size of each group when stored (after later pruning: minus the pruned).
    pub experts: Vec<u16>,
    /// r as f16 bit patterns.
    pub input: Vec<u16>,
    /// Stored entries per group; `index` and `value` hold group 0's first.
    pub counts: Vec<u16>,
    pub index: Vec<u16>,
    /// f16 bit patterns.
    pub value: Vec<u16>,
}

impl ReplaySample {
    fn payload_bytes(&self) -> usize {
        4 + 2 * self.experts.len() + 2 * self.counts.len() + 2 * self.input.len() + 4 * self.index.len()
    }
}

/// The buffer: every task's samples, in the order pushed (or read).
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayBuffer {
    groups: usize,
    input_dim: usize,
    samples: Vec<ReplaySample>,
}

fn to_f16_bits(op: &'static str, what: &str, v: f32) -> Result<u16> {
    if !v.is_finite() || v.abs() > f16::MAX.to_f32() {
        return Err(shape_err(op, format!("{what} = {v} is not representable in float16")));
    }
    Ok(f16::from_f32(v).to_bits())
}

fn u16_le(v: &[u16]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn from_u16_le(b: &[u8]) -> Vec<u16> {
    b.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect()
}

impl ReplayBuffer {
    /// An empty buffer for `groups` sub-modules and router inputs of `input_dim` values.
    pub fn new(groups: usize, input_dim: usize) -> Self {
        ReplayBuffer { groups, input_dim, samples: Vec::new() }
    }

    pub fn groups(&self) -> usize {
        self.groups
    }

    pub fn input_dim(&self) -> usize {
        self.input_dim
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn samples(&self) -> &[ReplaySample] {
        &self.samples
    }

    /// Samples per task.
    pub fn task_counts(&self) -> BTreeMap<u32, usize> {
        let mut m = BTreeMap::new();
        for s in &self.samples {
            *m.entry(s.task).or_insert(0) += 1;
        }
        m
    }

    /// Stores one sample: `r` (input_dim), `c` dense (M, D) row-major with D =
    /// `experts_per_group`. Every non-zero of c is kept (whatever their number), as f16.
    pub fn push(&mut self, task: u32, r: &[f32], c: &[f32], experts_per_group: usize) -> Result<()> {
        self.push_sized(task, r, c, &vec![experts_per_group; self.groups])
    }

    /// As [`ReplayBuffer::push`] for libraries of different sizes per group: `c` holds
    /// group g's `sizes[g]` coefficients after those of groups < g.
    pub fn push_sized(&mut self, task: u32, r: &[f32], c: &[f32], sizes: &[usize]) -> Result<()> {
        const OP: &str = "replay push";
        let m = self.groups;
        if r.len() != self.input_dim {
            return Err(shape_err(OP, format!("router input has {} values, buffer holds {}", r.len(), self.input_dim)));
        }
        if sizes.len() != m || c.len() != sizes.iter().sum::<usize>() {
            return Err(shape_err(OP, format!("{} coefficients are not {m} groups of {sizes:?}", c.len())));
        }
        if let Some(d) = sizes.iter().find(|&&d| d > usize::from(u16::MAX)) {
            return Err(shape_err(OP, format!("{d} experts per group: at most {} can be stored", u16::MAX)));
        }
        let input =
            r.iter().enumerate().map(|(i, &v)| to_f16_bits(OP, &format!("r[{i}]"), v)).collect::<Result<_>>()?;
        let mut counts = Vec::with_capacity(m);
        let (mut index, mut value) = (Vec::new(), Vec::new());
        let mut at = 0;
        for (g, &d) in sizes.iter().enumerate() {
            let mut n = 0u16;
            for (i, &v) in c[at..at + d].iter().enumerate() {
                if v != 0.0 {
                    index.push(i as u16);
                    value.push(to_f16_bits(OP, &format!("c[{g}][{i}]"), v)?);
                    n += 1;
                }
            }
            counts.push(n);
            at += d;
        }
        let experts = sizes.iter().map(|&d| d as u16).collect();
        self.samples.push(ReplaySample { task, experts, input, counts, index, value });
        Ok(())
    }

    /// Stores a batch: r (B, input_dim), c (B, M·D), any float dtype, any device.
    pub fn push_batch(&mut self, task: u32, r: &Tensor, c: &Tensor, experts_per_group: usize) -> Result<()> {
        let r: Vec<Vec<f32>> = r.to_dtype(candle_core::DType::F32)?.to_vec2()?;
        let c: Vec<Vec<f32>> = c.to_dtype(candle_core::DType::F32)?.to_vec2()?;
        if r.len() != c.len() {
            return Err(shape_err(
                "replay push",
                format!("{} router inputs for {} coefficient rows", r.len(), c.len()),
            ));
        }
        for (r, c) in r.iter().zip(&c) {
            self.push(task, r, c, experts_per_group)?;
        }
        Ok(())
    }

    /// Bytes of the compact payload (formula in the module doc).
    pub fn payload_bytes(&self) -> usize {
        self.samples.iter().map(ReplaySample::payload_bytes).sum()
    }

    /// Bytes the release's dense fp32 store would take for the same samples at D = `d`:
    /// 4·(input + M·d) per sample.
    pub fn dense_fp32_bytes(&self, d: usize) -> usize {
        self.samples.len() * 4 * (self.input_dim + self.groups * d)
    }

    /// Every sample as dense f32 tensors: r (N, input), c (N, M·d_new), group-major,
    /// zero-padded for experts a sample did not have.
    pub fn tensors(&self, d_new: usize, device: &Device) -> Result<(Tensor, Tensor)> {
        let all: Vec<usize> = (0..self.samples.len()).collect();
        self.batch(&all, d_new, device)
    }

    /// The samples at `indices` (a shuffled mini-batch), as [`ReplayBuffer::tensors`].
    pub fn batch(&self, indices: &[usize], d_new: usize, device: &Device) -> Result<(Tensor, Tensor)> {
        self.batch_sized(indices, &vec![d_new; self.groups], device)
    }

    /// As [`ReplayBuffer::batch`] for libraries of different sizes per group (after
    /// pruning): group g's coefficients are the `sizes[g]` columns after those of groups < g.
    pub fn batch_sized(&self, indices: &[usize], sizes: &[usize], device: &Device) -> Result<(Tensor, Tensor)> {
        const OP: &str = "replay batch";
        let (n, m, k) = (indices.len(), self.groups, self.input_dim);
        if sizes.len() != m {
            return Err(shape_err(OP, format!("{} group sizes for {m} groups", sizes.len())));
        }
        let width: usize = sizes.iter().sum();
        let offsets: Vec<usize> = sizes.iter().scan(0, |a, &s| Some(std::mem::replace(a, *a + s))).collect();
        let mut r = Vec::with_capacity(n * k);
        let mut c = vec![0f32; n * width];
        for (row, &i) in indices.iter().enumerate() {
            let s = self
                .samples
                .get(i)
                .ok_or_else(|| shape_err(OP, format!("sample {i} of a buffer of {}", self.samples.len())))?;
            if let Some(g) = (0..m).find(|&g| usize::from(s.experts[g]) > sizes[g]) {
                return Err(shape_err(
                    OP,
                    format!("sample {i} has {} experts in group {g}, cannot pad down to {}", s.experts[g], sizes[g]),
                ));
            }
            r.extend(s.input.iter().map(|&b| f16::from_bits(b).to_f32()));
            let mut at = 0;
            for (g, &cnt) in s.counts.iter().enumerate() {
                let base = row * width + offsets[g];
                for e in at..at + usize::from(cnt) {
                    c[base + usize::from(s.index[e])] = f16::from_bits(s.value[e]).to_f32();
                }
                at += usize::from(cnt);
            }
        }
        Ok((Tensor::from_vec(r, (n, k), device)?, Tensor::from_vec(c, (n, width), device)?))
    }

    /// Pruning: drops the entries of experts `removed` (current numbering) of `group` and
    /// renumbers that group's later experts, in every sample.
    pub fn remove_experts(&mut self, group: usize, removed: &[usize]) -> Result<()> {
        if group >= self.groups {
            return Err(shape_err("replay remove_experts", format!("group {group} of {}", self.groups)));
        }
        let mut removed = removed.to_vec();
        removed.sort_unstable();
        removed.dedup();
        let below = |i: usize| removed.partition_point(|&r| r < i);
        for s in &mut self.samples {
            let start: usize = s.counts[..group].iter().map(|&c| usize::from(c)).sum();
            let end = start + usize::from(s.counts[group]);
            let mut kept = 0u16;
            let (mut index, mut value) = (s.index[..start].to_vec(), s.value[..start].to_vec());
            for e in start..end {
                let i = usize::from(s.index[e]);
                if removed.binary_search(&i).is_err() {
                    index.push((i - below(i)) as u16);
                    value.push(s.value[e]);
                    kept += 1;
                }
            }
            index.extend_from_slice(&s.index[end..]);
            value.extend_from_slice(&s.value[end..]);
            s.index = index;
            s.value = value;
            s.counts[group] = kept;
            let d = usize::from(s.experts[group]);
            s.experts[group] = (d - below(d)) as u16;
        }
        Ok(())
    }

    /// Appends another buffer's samples (same groups and input size).
    pub fn extend(&mut self, other: ReplayBuffer) -> Result<()> {
        if (other.groups, other.input_dim) != (self.groups, self.input_dim) {
            return Err(shape_err(
                "replay extend",
                format!(
                    "buffer of {} groups × input {} into one of {} groups × input {}",
                    other.groups, other.input_dim, self.groups, self.input_dim
                ),
            ));
        }
        self.samples.extend(other.samples);
        Ok(())
    }

    /// Writes the buffer as an MCAP file, under a temporary name in the same folder,
    /// renamed to `path` when complete.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let ferr = |msg: String| LearnError::File { path: path.to_path_buf(), msg };
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        let tmp = crate::atomic::temp_file(dir, ".dmpel-replay-", ".mcap.tmp")
            .map_err(|e| ferr(format!("cannot create a temporary file in {}: {e}", dir.display())))?;
        let (file, tmp_path) = tmp.into_parts();
        let mut w = container::write_options(Some(mcap::Compression::Zstd), 1 << 20, None)
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(|e| ferr(e.to_string()))?;
        let mcap_err = |e: mcap::McapError| ferr(e.to_string());
        let sid = w.add_schema(SAMPLE_SCHEMA, SCHEMA_ENCODING, SAMPLE_DEF.as_bytes()).map_err(mcap_err)?;
        let ch = w.add_channel(sid, REPLAY_TOPIC, MESSAGE_ENCODING, &BTreeMap::new()).map_err(mcap_err)?;
        for (i, s) in self.samples.iter().enumerate() {
            let header =
                MessageHeader { channel_id: ch, sequence: i as u32, log_time: i as u64, publish_time: i as u64 };
            w.write_to_known_channel(&header, &encode_sample(self.groups, s)).map_err(mcap_err)?;
        }
        let tasks = serde_json::to_string(&self.task_counts()).unwrap_or_default();
        let info = BTreeMap::from([
            ("format".to_string(), REPLAY_FORMAT.to_string()),
            ("format_version".to_string(), REPLAY_FORMAT_VERSION.to_string()),
            ("tool".to_string(), TOOL.to_string()),
            ("groups".to_string(), self.groups.to_string()),
            ("input_dim".to_string(), self.input_dim.to_string()),
            ("num_samples".to_string(), self.samples.len().to_string()),
            ("task_counts".to_string(), tasks),
            ("value_dtype".to_string(), "float16".to_string()),
        ]);
        w.write_metadata(&Metadata { name: "dmpel".into(), metadata: info }).map_err(mcap_err)?;
        w.finish().map_err(mcap_err)?;
        let bw = w.into_inner();
        let f = bw.into_inner().map_err(|e| ferr(e.error().to_string()))?;
        f.sync_all().map_err(|e| ferr(e.to_string()))?;
        tmp_path.persist(path).map_err(|e| ferr(e.error.to_string()))?;
        drop(f);
        Ok(())
    }

    /// Reads a file written by [`ReplayBuffer::write`], checking every message.
    pub fn read(path: impl AsRef<Path>) -> Result<ReplayBuffer> {
        let path = path.as_ref();
        let ferr = |msg: String| LearnError::File { path: path.to_path_buf(), msg };
        let bytes = std::fs::read(path).map_err(|e| ferr(format!("cannot read: {e}")))?;
        let c = Container::from_bytes(bytes.as_slice()).map_err(|e| ferr(e.to_string()))?;
        let info = c.record("dmpel").map_err(|e| ferr(e.to_string()))?;
        container::check_format("dmpel", info, Some(REPLAY_FORMAT), REPLAY_FORMAT_VERSION)
            .map_err(|e| ferr(e.to_string()))?;
        let field = |k: &str| -> Result<&str> {
            info.get(k).map(String::as_str).ok_or_else(|| ferr(format!("metadata `dmpel`: missing `{k}`")))
        };
        let number = |k: &str| -> Result<usize> {
            let v = field(k)?;
            v.parse().map_err(|_| ferr(format!("metadata `dmpel`: `{k}` = `{v}` is not a count")))
        };
        let (groups, input_dim, num_samples) = (number("groups")?, number("input_dim")?, number("num_samples")?);
        if groups == 0 || groups > usize::from(u16::MAX) {
            return Err(ferr(format!("metadata `dmpel`: groups = {groups} is out of range")));
        }
        let mut buf = ReplayBuffer::new(groups, input_dim);
        for (i, msg) in mcap::MessageStream::new(&bytes).map_err(|e| ferr(e.to_string()))?.enumerate() {
            let msg = msg.map_err(|e| ferr(format!("message {i}: {e}")))?;
            let ch = &msg.channel;
            let schema = ch.schema.as_ref().map(|s| (s.name.as_str(), s.encoding.as_str()));
            if ch.topic != REPLAY_TOPIC
                || schema != Some((SAMPLE_SCHEMA, SCHEMA_ENCODING))
                || ch.message_encoding != MESSAGE_ENCODING
            {
                return Err(ferr(format!(
                    "message {i}: channel {} ({:?}, {}) is not {REPLAY_TOPIC} ({SAMPLE_SCHEMA}, {MESSAGE_ENCODING})",
                    ch.topic, schema, ch.message_encoding
                )));
            }
            let s = decode_sample(&msg.data, groups, input_dim).map_err(|e| ferr(format!("sample {i}: {e}")))?;
            buf.samples.push(s);
        }
        if buf.samples.len() != num_samples {
            return Err(ferr(format!(
                "metadata `dmpel`: num_samples = {num_samples}, the file holds {} samples",
                buf.samples.len()
            )));
        }
        Ok(buf)
    }

    /// Reads several files (one per task, say) into one buffer, in the order given.
    pub fn read_many<P: AsRef<Path>>(paths: &[P]) -> Result<ReplayBuffer> {
        let mut out: Option<ReplayBuffer> = None;
        for p in paths {
            let b = ReplayBuffer::read(p)?;
            match &mut out {
                None => out = Some(b),
                Some(o) => {
                    if (b.groups, b.input_dim) != (o.groups, o.input_dim) {
                        return Err(LearnError::File {
                            path: p.as_ref().to_path_buf(),
                            msg: format!(
                                "{} groups × input {}, the files before it hold {} groups × input {}",
                                b.groups, b.input_dim, o.groups, o.input_dim
                            ),
                        });
                    }
                    o.samples.extend(b.samples);
                }
            }
        }
        out.ok_or_else(|| shape_err("replay read_many", "no files given"))
    }
}

fn encode_sample(groups: usize, s: &ReplaySample) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(32 + 2 * (s.input.len() + 2 * groups + 2 * s.index.len()));
    w.u32(s.task);
    w.u16(groups as u16);
    w.primitive_seq(2, &u16_le(&s.experts));
    w.primitive_seq(2, &u16_le(&s.input));
    w.primitive_seq(2, &u16_le(&s.counts));
    w.primitive_seq(2, &u16_le(&s.index));
    w.primitive_seq(2, &u16_le(&s.value));
    w.finish()
}

/// Why a sample message is refused: the field, and what is wrong with it.
#[derive(Debug)]
struct FieldError(Cow<'static, str>, String);

impl std::fmt::Display for FieldError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "field `{}`: {}", self.0, self.1)
    }
}

fn decode_sample(msg: &[u8], groups: usize, input_dim: usize) -> std::result::Result<ReplaySample, FieldError> {
    let cdr = |field: &'static str| move |e: CdrError| FieldError(field.into(), e.to_string());
    let mut r = CdrReader::new(msg).map_err(cdr("task"))?;
    let task = r.u32().map_err(cdr("task"))?;
    let g = r.u16().map_err(cdr("groups"))?;
    let experts = from_u16_le(r.primitive_seq(2).map_err(cdr("experts"))?);
    let input = from_u16_le(r.primitive_seq(2).map_err(cdr("router_input_f16"))?);
    let counts = from_u16_le(r.primitive_seq(2).map_err(cdr("counts"))?);
    let index = from_u16_le(r.primitive_seq(2).map_err(cdr("index"))?);
    let value = from_u16_le(r.primitive_seq(2).map_err(cdr("value_f16"))?);
    r.finish().map_err(cdr("value_f16"))?;
    let bad = |field: &'static str, msg: String| Err(FieldError(field.into(), msg));
    if usize::from(g) != groups {
        return bad("groups", format!("{g}, the buffer has {groups}"));
    }
    if experts.len() != groups {
        return bad("experts", format!("{} values for {groups} groups", experts.len()));
    }
    if input.len() != input_dim {
        return bad("router_input_f16", format!("{} values, the buffer's input_dim is {input_dim}", input.len()));
    }
    if let Some(i) = input.iter().position(|&b| !f16::from_bits(b).is_finite()) {
        return bad("router_input_f16", format!("value {i} is not finite"));
    }
    if counts.len() != groups {
        return bad("counts", format!("{} values for {groups} groups", counts.len()));
    }
    let total: usize = counts.iter().map(|&c| usize::from(c)).sum();
    if index.len() != total || value.len() != total {
        return bad("index", format!("{} indices and {} values for {total} counted entries", index.len(), value.len()));
    }
    let mut at = 0;
    for (gi, &cnt) in counts.iter().enumerate() {
        let ix = &index[at..at + usize::from(cnt)];
        if let Some(&i) = ix.iter().find(|&&i| i >= experts[gi]) {
            return bad("index", format!("expert {i} in group {gi}, which has {} experts", experts[gi]));
        }
        if ix.windows(2).any(|w| w[0] >= w[1]) {
            return bad("index", format!("indices of group {gi} are not strictly ascending: {ix:?}"));
        }
        at += usize::from(cnt);
    }
    if let Some(i) = value.iter().position(|&b| !f16::from_bits(b).is_finite()) {
        return bad("value_f16", format!("value {i} is not finite"));
    }
    Ok(ReplaySample { task, experts, input, counts, index, value })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::router::{pad_coefficients, top_k_per_group};
    use crate::rng::SplitMix64;

    const M: usize = 6;
    const K: usize = 3;

    /// A seeded buffer: `n` samples of task `task`, input `input`, coefficients from
    /// the router's own top-k of random scores in [0, 2].
    fn filled(rng: &mut SplitMix64, buf: &mut ReplayBuffer, task: u32, n: usize, d: usize) -> (Tensor, Tensor) {
        let r = rng.normal_tensor((n, buf.input_dim()), candle_core::DType::F32, &Device::Cpu).expect("r");
        let s = (rng.uniform_tensor((n, M * d), 1.0, candle_core::DType::F32, &Device::Cpu).expect("s") + 1.0)
            .expect("shift");
        let c = top_k_per_group(&s, M, K).expect("top-k");
        buf.push_batch(task, &r, &c, d).expect("push");
        (r, c)
    }

    fn f16_round(t: &Tensor) -> Vec<Vec<f32>> {
        t.to_vec2::<f32>()
            .expect("vec")
            .iter()
            .map(|r| r.iter().map(|&v| f16::from_f32(v).to_f32()).collect())
            .collect()
    }

    #[test]
    fn tensors_are_the_inputs_at_f16_precision_and_pad_for_growth() {
        let mut rng = SplitMix64::new(1);
        let mut buf = ReplayBuffer::new(M, 40);
        let (r0, c0) = filled(&mut rng, &mut buf, 0, 5, 4);
        let (r1, c1) = filled(&mut rng, &mut buf, 1, 3, 5);
        assert_eq!(buf.len(), 8);
        assert_eq!(buf.task_counts(), BTreeMap::from([(0, 5), (1, 3)]));
        let (r, c) = buf.tensors(6, &Device::Cpu).expect("tensors");
        assert_eq!((r.dims2().expect("r"), c.dims2().expect("c")), ((8, 40), (8, M * 6)));
        let want_r = Tensor::cat(&[&r0, &r1], 0).expect("cat");
        let want_c =
            Tensor::cat(&[&pad_coefficients(&c0, M, 6).expect("pad"), &pad_coefficients(&c1, M, 6).expect("pad")], 0)
                .expect("cat");
        assert_eq!(r.to_vec2::<f32>().expect("r"), f16_round(&want_r));
        assert_eq!(c.to_vec2::<f32>().expect("c"), f16_round(&want_c));
        // and the f16 error is as small as it should be
        let err = (r - want_r).expect("d").abs().expect("a").max_all().expect("m").to_scalar::<f32>().expect("s");
        assert!(err > 0.0 && err < 4e-3, "{err}");
        // a batch is the same rows
        let (br, bc) = buf.batch(&[6, 1], 6, &Device::Cpu).expect("batch");
        let (r, c) = buf.tensors(6, &Device::Cpu).expect("tensors");
        assert_eq!(
            br.to_vec2::<f32>().expect("b"),
            [r.get(6).expect("6"), r.get(1).expect("1")].map(|t| t.to_vec1::<f32>().expect("v"))
        );
        assert_eq!(
            bc.get(0).expect("0").to_vec1::<f32>().expect("v"),
            c.get(6).expect("6").to_vec1::<f32>().expect("v")
        );
        // a library smaller than a sample's is refused
        assert!(matches!(buf.tensors(4, &Device::Cpu), Err(LearnError::Shape { .. })));
        assert!(buf.batch(&[8], 6, &Device::Cpu).is_err());
    }

    #[test]
    fn payload_is_the_compact_formula() {
        let mut rng = SplitMix64::new(2);
        let input = 2057;
        let mut buf = ReplayBuffer::new(M, input);
        filled(&mut rng, &mut buf, 0, 10, 8);
        // every group holds exactly top-k entries
        assert!(buf.samples().iter().all(|s| s.counts == vec![K as u16; M]));
        let per = 4 + 2 * M + 2 * M + 2 * input + 4 * M * K;
        assert_eq!(buf.payload_bytes(), 10 * per);
        assert_eq!(buf.dense_fp32_bytes(8), 10 * 4 * (input + M * 8));
        // any number of non-zeros is kept
        let mut c = vec![0f32; M * 8];
        c[..8].fill(0.5);
        buf.push(1, &vec![0.25; input], &c, 8).expect("push");
        assert_eq!(buf.samples()[10].counts, [8, 0, 0, 0, 0, 0]);
        assert_eq!(buf.payload_bytes(), 10 * per + 4 + 4 * M + 2 * input + 4 * 8);
    }

    #[test]
    fn bad_pushes_are_refused() {
        let mut buf = ReplayBuffer::new(2, 3);
        assert!(buf.push(0, &[0.0; 2], &[0.0; 4], 2).is_err());
        assert!(buf.push(0, &[0.0; 3], &[0.0; 5], 2).is_err());
        assert!(buf.push(0, &[f32::NAN, 0.0, 0.0], &[0.0; 4], 2).is_err());
        assert!(buf.push(0, &[1e6, 0.0, 0.0], &[0.0; 4], 2).is_err());
        assert!(buf.push(0, &[0.0; 3], &[0.0, f32::INFINITY, 0.0, 0.0], 2).is_err());
        assert!(buf.is_empty());
    }

    #[test]
    fn remove_experts_drops_and_renumbers() {
        let mut buf = ReplayBuffer::new(2, 1);
        // group 0 over 5 experts, group 1 over 5; a second sample stored with 3
        buf.push(0, &[1.0], &[0.5, 0.0, 1.0, 0.25, 1.5, 0.0, 2.0, 0.0, 0.0, 0.75], 5).expect("push");
        buf.push(1, &[1.0], &[0.0, 1.0, 0.5, 1.25, 0.0, 0.0], 3).expect("push");
        buf.remove_experts(0, &[3, 1, 1]).expect("remove");
        // group 0 shrank to 3 experts (0, 2, 4 → 0, 1, 2); group 1 still has 5
        assert!(buf.tensors(4, &Device::Cpu).is_err());
        let (_, c) = buf.tensors(5, &Device::Cpu).expect("tensors");
        assert_eq!(
            c.to_vec2::<f32>().expect("c"),
            [
                vec![0.5, 1.0, 1.5, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.75],
                // sample 1 had experts 0..3; expert 1 removed → 0, 2 → 0, 1
                vec![0.0, 0.5, 0.0, 0.0, 0.0, 1.25, 0.0, 0.0, 0.0, 0.0],
            ]
        );
        assert_eq!(buf.samples()[0].experts, [3, 5]);
        assert_eq!(buf.samples()[1].experts, [2, 3]);
        assert!(buf.remove_experts(2, &[0]).is_err());
    }

    #[test]
    fn file_round_trip_is_exact_and_small() {
        let dir = tempfile::tempdir().expect("tmp");
        let mut rng = SplitMix64::new(3);
        let mut a = ReplayBuffer::new(M, 2057);
        filled(&mut rng, &mut a, 0, 200, 9);
        filled(&mut rng, &mut a, 1, 200, 10);
        let mut b = ReplayBuffer::new(M, 2057);
        filled(&mut rng, &mut b, 2, 100, 3);
        let (pa, pb) = (dir.path().join("task_0_1.replay.mcap"), dir.path().join("task_2.replay.mcap"));
        a.write(&pa).expect("write");
        b.write(&pb).expect("write");
        let back = ReplayBuffer::read(&pa).expect("read");
        assert_eq!(back, a);
        let size = std::fs::metadata(&pa).expect("stat").len() as usize;
        println!(
            "replay file: {} samples, {size} bytes on disk, payload {} bytes, dense fp32 at D=10 {} bytes",
            a.len(),
            a.payload_bytes(),
            a.dense_fp32_bytes(10)
        );
        // the file is the payload plus per-message framing (CDR lengths, record headers),
        // less what zstd finds in f16 normals
        assert!(size < a.payload_bytes() + 64 * a.len() + 4096, "{size}");
        // r dominates: f16 halves it; c shrinks from 4·M·D to 4·M·k bytes
        let per = (a.payload_bytes() / a.len(), a.dense_fp32_bytes(10) / a.len());
        assert_eq!(per, (4 + 4 * M + 2 * 2057 + 4 * M * K, 4 * (2057 + M * 10)));
        let merged = ReplayBuffer::read_many(&[&pa, &pb]).expect("read_many");
        let mut want = a.clone();
        want.extend(b).expect("extend");
        assert_eq!(merged, want);
        assert_eq!(merged.task_counts(), BTreeMap::from([(0, 200), (1, 200), (2, 100)]));
        // no temporary files left behind
        assert_eq!(std::fs::read_dir(dir.path()).expect("ls").count(), 2);
    }

    #[test]
    fn bad_files_name_the_file_and_field() {
        let dir = tempfile::tempdir().expect("tmp");
        let mut a = ReplayBuffer::new(2, 3);
        a.push(0, &[1.0, 2.0, 3.0], &[0.0, 1.0, 0.5, 0.0], 2).expect("push");
        let p = dir.path().join("a.replay.mcap");
        a.write(&p).expect("write");
        let other = ReplayBuffer::new(3, 3);
        let q = dir.path().join("b.replay.mcap");
        other.write(&q).expect("write");
        let msg = ReplayBuffer::read_many(&[&p, &q]).expect_err("mismatch").to_string();
        assert!(msg.contains("b.replay.mcap") && msg.contains("3 groups"), "{msg}");

        // a truncated file
        let bytes = std::fs::read(&p).expect("read");
        let t = dir.path().join("t.replay.mcap");
        std::fs::write(&t, &bytes[..bytes.len() / 2]).expect("write");
        let msg = ReplayBuffer::read(&t).expect_err("truncated").to_string();
        assert!(msg.starts_with(&t.display().to_string()), "{msg}");

        // a sample whose router input has the wrong length
        let bad = ReplaySample { input: vec![0; 2], ..a.samples()[0].clone() };
        let bad_buf = ReplayBuffer { groups: 2, input_dim: 3, samples: vec![bad] };
        let u = dir.path().join("u.replay.mcap");
        bad_buf.write(&u).expect("write");
        let msg = ReplayBuffer::read(&u).expect_err("bad input").to_string();
        assert!(msg.contains("u.replay.mcap") && msg.contains("sample 0: field `router_input_f16`"), "{msg}");

        // an index beyond its group's library
        let bad = ReplaySample { index: vec![2, 0], ..a.samples()[0].clone() };
        let bad_buf = ReplayBuffer { groups: 2, input_dim: 3, samples: vec![bad] };
        bad_buf.write(&u).expect("write");
        let msg = ReplayBuffer::read(&u).expect_err("bad index").to_string();
        assert!(msg.contains("field `index`: expert 2 in group 0"), "{msg}");

        // a missing file
        assert!(ReplayBuffer::read(dir.path().join("missing.mcap"))
            .expect_err("missing")
            .to_string()
            .contains("missing.mcap"));
    }
}
