//! LIBERO's HDF5 demonstration files (one file per task, as LIBERO's
//! `scripts/create_dataset.py` writes them).
//!
//! Two phases, as rerun's loaders do: `plan` walks the metadata only and fails fast on
//! any structural problem, before an output exists; `read_demo` then streams one
//! demonstration at a time.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use hdf5::types::{FixedAscii, FixedUnicode, FloatSize, IntSize, TypeDescriptor, VarLenAscii, VarLenUnicode};
use serde::{Deserialize, Serialize};

use crate::format::attrs::{Attr, AttrMap, Charset, StringsAttr};
use crate::format::dtype::{Array, DType};
use crate::format::KeySpec;

/// Keys every LIBERO demo must have, with their element class and row shape
/// (`None`: any size along that axis).
const REQUIRED: &[(&str, Class, &[Option<usize>])] = &[
    ("actions", Class::Float, &[Some(7)]),
    ("obs/joint_states", Class::Float, &[Some(7)]),
    ("obs/gripper_states", Class::Float, &[Some(2)]),
    ("obs/agentview_rgb", Class::Uint8, &[None, None, Some(3)]),
    ("obs/eye_in_hand_rgb", Class::Uint8, &[None, None, Some(3)]),
];

#[derive(Clone, Copy, PartialEq)]
enum Class {
    Float,
    Uint8,
}

/// Per-step keys LIBERO's own files hold; `inspect` names the others.
pub const LIBERO_KEYS: &[&str] = &[
    "actions",
    "dones",
    "obs/agentview_rgb",
    "obs/ee_ori",
    "obs/ee_pos",
    "obs/ee_states",
    "obs/eye_in_hand_rgb",
    "obs/gripper_states",
    "obs/joint_states",
    "rewards",
    "robot_states",
    "states",
];

/// Longest fixed-length string kept (bytes).
pub const MAX_FIXED_STRING: usize = 1024;
/// Largest dataset kept as metadata rather than as a channel (bytes of elements).
pub const MAX_EXTRA_BYTES: usize = 16 << 20;

/// Content beyond LIBERO's layout (robomimic's `mask` filter keys, groups users add),
/// kept by HDF5 path in the `hdf5.extra` metadata record: groups (with their attributes),
/// datasets that are not per-step arrays (with their value), and the attributes of
/// nested groups and of per-step datasets (whose values are channels).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Extra {
    pub kind: ExtraKind,
    #[serde(default, skip_serializing_if = "AttrMap::is_empty")]
    pub attrs: AttrMap,
    /// A dataset's content when it is not a channel (same typed JSON as attributes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value: Option<Attr>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExtraKind {
    Group,
    Dataset,
}

/// Extras by HDF5 path (`mask/train`, `data/demo_0/annotations`), sorted: parents first.
pub type ExtraMap = BTreeMap<String, Extra>;

/// The control rate LIBERO records at, when `env_args` does not say.
pub const DEFAULT_CONTROL_HZ: f64 = 20.0;

#[derive(Debug, thiserror::Error)]
pub enum LiberoError {
    #[error("{0}: is a Git LFS pointer, not HDF5 data; hint: fetch the data with `git lfs pull`")]
    LfsPointer(PathBuf),
    #[error("{0}: not a readable HDF5 file ({1})")]
    Open(PathBuf, String),
    #[error("{path}: {key}: {msg}")]
    Key { path: PathBuf, key: String, msg: String },
}

/// What one source file holds, checked, before any data is read.
#[derive(Clone, Debug)]
pub struct Plan {
    pub path: PathBuf,
    /// Task name: the file stem without LIBERO's `_demo` suffix.
    pub task: String,
    pub language_instruction: String,
    pub control_rate_hz: f64,
    pub image_convention: String,
    pub root_attrs: AttrMap,
    pub data_attrs: AttrMap,
    /// Everything else the file holds (see [`Extra`]).
    pub extra: ExtraMap,
    /// Per-step arrays, in source (alphabetical) order.
    pub keys: Vec<KeySpec>,
    pub demos: Vec<DemoPlan>,
    /// Bytes of array data to read.
    pub data_bytes: u64,
}

#[derive(Clone, Debug)]
pub struct DemoPlan {
    pub name: String,
    pub num_steps: usize,
    pub attrs: AttrMap,
}

fn key_err(path: &Path, key: impl Into<String>, msg: impl Into<String>) -> LiberoError {
    LiberoError::Key { path: path.to_path_buf(), key: key.into(), msg: msg.into() }
}

/// The element type of an HDF5 type, if it is one the format carries.
pub fn dtype_of(desc: &TypeDescriptor) -> Option<DType> {
    Some(match desc {
        TypeDescriptor::Integer(IntSize::U1) => DType::Int8,
        TypeDescriptor::Integer(IntSize::U2) => DType::Int16,
        TypeDescriptor::Integer(IntSize::U4) => DType::Int32,
        TypeDescriptor::Integer(IntSize::U8) => DType::Int64,
        TypeDescriptor::Unsigned(IntSize::U1) => DType::Uint8,
        TypeDescriptor::Unsigned(IntSize::U2) => DType::Uint16,
        TypeDescriptor::Unsigned(IntSize::U4) => DType::Uint32,
        TypeDescriptor::Unsigned(IntSize::U8) => DType::Uint64,
        TypeDescriptor::Float(FloatSize::U4) => DType::Float32,
        TypeDescriptor::Float(FloatSize::U8) => DType::Float64,
        _ => return None,
    })
}

fn describe(desc: &TypeDescriptor) -> String {
    match desc {
        TypeDescriptor::Boolean => "bool".into(),
        TypeDescriptor::Enum(_) => "enum (h5py's bool is one)".into(),
        TypeDescriptor::Compound(_) => "compound".into(),
        TypeDescriptor::FixedAscii(n) => format!("fixed-length ascii string ({n} bytes)"),
        TypeDescriptor::FixedUnicode(n) => format!("fixed-length utf-8 string ({n} bytes)"),
        TypeDescriptor::VarLenAscii => "variable-length ascii string".into(),
        TypeDescriptor::VarLenUnicode => "variable-length utf-8 string".into(),
        other => format!("{other:?}").to_lowercase(),
    }
}

/// Reads a container's elements as raw little-endian bytes of `dtype`.
fn read_bytes(c: &hdf5::Container, dtype: DType) -> hdf5::Result<Vec<u8>> {
    fn bytes_of<T: hdf5::H5Type + bytemuck::Pod>(c: &hdf5::Container) -> hdf5::Result<Vec<u8>> {
        Ok(bytemuck::cast_slice::<T, u8>(&c.read_raw::<T>()?).to_vec())
    }
    match dtype {
        DType::Uint8 => c.read_raw::<u8>(),
        DType::Int8 => bytes_of::<i8>(c),
        DType::Uint16 => bytes_of::<u16>(c),
        DType::Int16 => bytes_of::<i16>(c),
        DType::Uint32 => bytes_of::<u32>(c),
        DType::Int32 => bytes_of::<i32>(c),
        DType::Uint64 => bytes_of::<u64>(c),
        DType::Int64 => bytes_of::<i64>(c),
        DType::Float32 => bytes_of::<f32>(c),
        DType::Float64 => bytes_of::<f64>(c),
    }
}

fn utf8(bytes: &[u8]) -> Result<String, String> {
    std::str::from_utf8(bytes).map(str::to_string).map_err(|e| format!("string is not valid UTF-8 ({e})"))
}

/// Reads an attribute's or a dataset's value with its exact type.
fn read_value(c: &hdf5::Container) -> Result<Attr, String> {
    let dt = c.dtype().map_err(|e| format!("unreadable type: {e}"))?;
    let desc = dt.to_descriptor().map_err(|e| format!("unreadable type: {e}"))?;
    let shape = c.shape();
    let fixed = |n: usize, cs: Charset| -> Result<(), String> {
        if n > MAX_FIXED_STRING {
            return Err(format!("fixed-length strings over {MAX_FIXED_STRING} bytes are not supported ({n})"));
        }
        let desc = if cs == Charset::Ascii { TypeDescriptor::FixedAscii(n) } else { TypeDescriptor::FixedUnicode(n) };
        match hdf5::Datatype::from_descriptor(&desc) {
            Ok(nullpad) if nullpad == dt => Ok(()),
            _ => Err("fixed-length strings other than null-padded ones (h5py's `S`) are not supported".into()),
        }
    };
    let strings = |cs, size, values: Vec<String>| Attr::Strings(StringsAttr::new(cs, size, shape.clone(), values));
    let e = |err: hdf5::Error| first_line(&err.to_string());
    Ok(match &desc {
        TypeDescriptor::VarLenUnicode => {
            let v = c.read_raw::<VarLenUnicode>().map_err(e)?;
            let v: Vec<String> = v.iter().map(|s| utf8(s.as_bytes())).collect::<Result<_, _>>()?;
            match (c.is_scalar(), v.len()) {
                (true, 1) => Attr::Utf8 { value: v.into_iter().next().unwrap_or_default() },
                _ => strings(Charset::Utf8, None, v),
            }
        }
        TypeDescriptor::VarLenAscii => {
            let v = c.read_raw::<VarLenAscii>().map_err(e)?;
            let v: Vec<String> = v.iter().map(|s| utf8(s.as_bytes())).collect::<Result<_, _>>()?;
            match (c.is_scalar(), v.len()) {
                (true, 1) => Attr::Ascii { value: v.into_iter().next().unwrap_or_default() },
                _ => strings(Charset::Ascii, None, v),
            }
        }
        TypeDescriptor::FixedAscii(n) => {
            fixed(*n, Charset::Ascii)?;
            let v = c.read_raw::<FixedAscii<MAX_FIXED_STRING>>().map_err(e)?;
            strings(Charset::Ascii, Some(*n), v.iter().map(|s| utf8(s.as_bytes())).collect::<Result<_, _>>()?)
        }
        TypeDescriptor::FixedUnicode(n) => {
            fixed(*n, Charset::Utf8)?;
            let v = c.read_raw::<FixedUnicode<MAX_FIXED_STRING>>().map_err(e)?;
            strings(Charset::Utf8, Some(*n), v.iter().map(|s| utf8(s.as_bytes())).collect::<Result<_, _>>()?)
        }
        d => match dtype_of(d) {
            Some(dt) => {
                let data = read_bytes(c, dt).map_err(e)?;
                Attr::from_array(&Array::new(dt, shape.clone(), data))?
            }
            None => return Err(format!("unsupported type {}", describe(d))),
        },
    })
}

/// Reads every attribute of an object with its exact type.
fn read_attrs(path: &Path, loc: &hdf5::Location, object: &str) -> Result<AttrMap, LiberoError> {
    let mut map = AttrMap::new();
    let names = loc.attr_names().map_err(|e| key_err(path, object, format!("cannot list attributes: {e}")))?;
    for name in names {
        let key = if object.is_empty() { format!("@{name}") } else { format!("{object}@{name}") };
        let a = loc.attr(&name).map_err(|e| key_err(path, &key, e.to_string()))?;
        map.insert(name, read_value(&a).map_err(|m| key_err(path, &key, m))?);
    }
    Ok(map)
}

/// Keeps a dataset that is not a channel: its value and attributes.
fn extra_dataset(path: &Path, ds: &hdf5::Dataset, full: &str) -> Result<Extra, LiberoError> {
    let elems: usize = ds.shape().iter().product();
    if elems.saturating_mul(ds.dtype().map(|t| t.size()).unwrap_or(1)) > MAX_EXTRA_BYTES {
        return Err(key_err(
            path,
            full,
            format!("is not a per-step array and too large to keep as metadata ({elems} elements)"),
        ));
    }
    let value = read_value(ds).map_err(|m| key_err(path, full, m))?;
    Ok(Extra { kind: ExtraKind::Dataset, attrs: read_attrs(path, ds, full)?, value: Some(value) })
}

/// Keeps everything below `g` (not a demonstration): groups, datasets, attributes.
fn collect_extra(path: &Path, g: &hdf5::Group, at: &str, out: &mut ExtraMap) -> Result<(), LiberoError> {
    for m in g.member_names().map_err(|e| key_err(path, at, e.to_string()))? {
        let full = if at.is_empty() { m.clone() } else { format!("{at}/{m}") };
        if let Ok(ds) = g.dataset(&m) {
            out.insert(full.clone(), extra_dataset(path, &ds, &full)?);
        } else if let Ok(sub) = g.group(&m) {
            let attrs = read_attrs(path, &sub, &full)?;
            out.insert(full.clone(), Extra { kind: ExtraKind::Group, attrs, value: None });
            collect_extra(path, &sub, &full, out)?;
        } else {
            return Err(key_err(path, &full, "is neither a group nor a dataset"));
        }
    }
    Ok(())
}

fn demo_number(name: &str) -> Option<u64> {
    name.strip_prefix("demo_")?.parse().ok()
}

/// Walks the file's structure and metadata, checking everything that can be checked
/// without reading the arrays.
pub fn plan(path: &Path) -> Result<Plan, LiberoError> {
    let mut head = [0u8; 64];
    let n = std::fs::File::open(path)
        .and_then(|mut f| f.read(&mut head))
        .map_err(|e| LiberoError::Open(path.into(), e.to_string()))?;
    if head[..n].starts_with(b"version https://git-lfs") {
        return Err(LiberoError::LfsPointer(path.into()));
    }
    let file = hdf5::File::open(path).map_err(|e| LiberoError::Open(path.into(), first_line(&e.to_string())))?;
    let root_attrs = read_attrs(path, &file, "")?;
    let mut extra = ExtraMap::new();
    let data =
        file.group("data").map_err(|_| key_err(path, "data", "missing group (not a LIBERO demonstration file)"))?;
    // Members beside `data` (robomimic's `mask` filter keys, anything users add) are kept.
    for m in file.member_names().map_err(|e| LiberoError::Open(path.into(), e.to_string()))? {
        if m == "data" {
            continue;
        }
        if let Ok(ds) = file.dataset(&m) {
            extra.insert(m.clone(), extra_dataset(path, &ds, &m)?);
        } else if let Ok(g) = file.group(&m) {
            extra.insert(m.clone(), Extra { kind: ExtraKind::Group, attrs: read_attrs(path, &g, &m)?, value: None });
            collect_extra(path, &g, &m, &mut extra)?;
        } else {
            return Err(key_err(path, &m, "is neither a group nor a dataset"));
        }
    }
    let data_attrs = read_attrs(path, &data, "data")?;
    let problem = data_attrs
        .get("problem_info")
        .and_then(Attr::as_str)
        .ok_or_else(|| key_err(path, "data@problem_info", "missing string attribute"))?;
    let problem: serde_json::Value =
        serde_json::from_str(problem).map_err(|e| key_err(path, "data@problem_info", format!("not JSON: {e}")))?;
    let language_instruction = problem
        .get("language_instruction")
        .and_then(|v| v.as_str())
        .ok_or_else(|| key_err(path, "data@problem_info", "has no string `language_instruction`"))?
        .to_string();
    let control_rate_hz = data_attrs
        .get("env_args")
        .and_then(Attr::as_str)
        .and_then(|s| serde_json::from_str::<serde_json::Value>(s).ok())
        .and_then(|v| v.pointer("/env_kwargs/control_freq").and_then(|f| f.as_f64()))
        .filter(|f| *f > 0.0)
        .unwrap_or(DEFAULT_CONTROL_HZ);
    let image_convention =
        data_attrs.get("macros_image_convention").and_then(Attr::as_str).unwrap_or("unknown").to_string();

    let mut names = data.member_names().map_err(|e| key_err(path, "data", e.to_string()))?;
    // Members of `data` that are not demonstrations are kept as extras.
    for m in names.iter().filter(|n| demo_number(n).is_none() || data.group(n).is_err()) {
        let full = format!("data/{m}");
        if let Ok(ds) = data.dataset(m) {
            extra.insert(full.clone(), extra_dataset(path, &ds, &full)?);
        } else if let Ok(g) = data.group(m) {
            extra.insert(
                full.clone(),
                Extra { kind: ExtraKind::Group, attrs: read_attrs(path, &g, &full)?, value: None },
            );
            collect_extra(path, &g, &full, &mut extra)?;
        } else {
            return Err(key_err(path, &full, "is neither a group nor a dataset"));
        }
    }
    names.retain(|n| demo_number(n).is_some() && data.group(n).is_ok());
    names.sort_by_key(|n| demo_number(n));
    if names.is_empty() {
        return Err(key_err(path, "data", "holds no demonstrations"));
    }

    let mut keys: Vec<KeySpec> = Vec::new();
    let mut demos = Vec::with_capacity(names.len());
    let mut data_bytes = 0u64;
    for name in &names {
        let g = data.group(name).map_err(|_| key_err(path, format!("data/{name}"), "is not a group"))?;
        let attrs = read_attrs(path, &g, &format!("data/{name}"))?;
        // Every dataset below the demo, with its path relative to the demo.
        let mut found: Vec<(String, hdf5::Dataset)> = Vec::new();
        collect_datasets(path, &g, "", &format!("data/{name}"), &mut found, &mut extra)?;
        found.sort_by(|a, b| a.0.cmp(&b.0));
        let mut steps: Option<(usize, String)> = None;
        let mut demo_keys = Vec::with_capacity(found.len());
        for (key, ds) in &found {
            let full = format!("data/{name}/{key}");
            let desc = ds
                .dtype()
                .and_then(|t| t.to_descriptor())
                .map_err(|e| key_err(path, &full, format!("unreadable type: {e}")))?;
            let dtype = dtype_of(&desc)
                .ok_or_else(|| key_err(path, &full, format!("unsupported dtype {}", describe(&desc))))?;
            let shape = ds.shape();
            let Some((&n, row)) = shape.split_first() else {
                return Err(key_err(path, &full, "is a scalar; expected one row per step"));
            };
            match &steps {
                None => steps = Some((n, key.clone())),
                Some((m, first)) if *m != n => {
                    return Err(key_err(path, &full, format!("has {n} steps but {first} has {m}")));
                }
                _ => {}
            }
            if let Some((_, class, want)) = REQUIRED.iter().find(|r| r.0 == key) {
                let class_ok = match class {
                    Class::Float => dtype.is_float(),
                    Class::Uint8 => dtype == DType::Uint8,
                };
                let shape_ok =
                    row.len() == want.len() && row.iter().zip(want.iter()).all(|(&d, w)| w.is_none_or(|w| w == d));
                if !class_ok || !shape_ok {
                    let want_s: Vec<String> = want.iter().map(|w| w.map_or("*".into(), |d| d.to_string())).collect();
                    let cls = if *class == Class::Float { "float" } else { "uint8" };
                    return Err(key_err(
                        path,
                        &full,
                        format!(
                            "expected {cls} array of shape (steps, {}), found {dtype} {shape:?}",
                            want_s.join(", ")
                        ),
                    ));
                }
            }
            data_bytes += (shape.iter().product::<usize>() * dtype.size()) as u64;
            demo_keys.push(KeySpec::new(key, dtype, row.to_vec()));
        }
        for (req, _, _) in REQUIRED {
            if !found.iter().any(|(k, _)| k == req) {
                return Err(key_err(path, format!("data/{name}/{req}"), "missing required dataset"));
            }
        }
        let num_steps = steps.map(|s| s.0).unwrap_or(0);
        if num_steps == 0 {
            return Err(key_err(path, format!("data/{name}"), "is an empty demonstration (0 steps)"));
        }
        if let Some(a) = attrs.get("num_samples") {
            let ns = a.to_array().ok().flatten().map(|a| a.to_f64());
            if ns.as_deref() != Some(&[num_steps as f64][..]) {
                return Err(key_err(
                    path,
                    format!("data/{name}@num_samples"),
                    format!("disagrees with the {num_steps} steps of its arrays"),
                ));
            }
        }
        if demos.is_empty() {
            keys = demo_keys;
        } else if demo_keys != keys {
            let diff = demo_keys
                .iter()
                .find(|k| !keys.contains(k))
                .map(|k| format!("data/{name}/{} ({} {:?})", k.key, k.dtype, k.shape))
                .or_else(|| keys.iter().find(|k| !demo_keys.contains(k)).map(|k| format!("data/{name}/{}", k.key)))
                .unwrap_or_else(|| format!("data/{name}"));
            return Err(key_err(path, diff, format!("keys, dtypes or shapes differ from {}", names[0])));
        }
        demos.push(DemoPlan { name: name.clone(), num_steps, attrs });
    }
    let task = path.file_stem().and_then(|s| s.to_str()).unwrap_or("task");
    let task = task.strip_suffix("_demo").unwrap_or(task).to_string();
    Ok(Plan {
        path: path.into(),
        task,
        language_instruction,
        control_rate_hz,
        image_convention,
        root_attrs,
        data_attrs,
        extra,
        keys,
        demos,
        data_bytes,
    })
}

fn first_line(s: &str) -> String {
    s.lines().next().unwrap_or(s).to_string()
}

/// The per-step datasets below a demo, by path relative to it; what else the demo holds
/// (attributes of nested groups and datasets, empty groups, datasets that cannot be
/// channels: strings, scalars) goes to `extra`.
fn collect_datasets(
    path: &Path,
    g: &hdf5::Group,
    prefix: &str,
    where_: &str,
    out: &mut Vec<(String, hdf5::Dataset)>,
    extra: &mut ExtraMap,
) -> Result<(), LiberoError> {
    let members = g.member_names().map_err(|e| key_err(path, where_, e.to_string()))?;
    if members.is_empty() && !prefix.is_empty() {
        extra
            .insert(format!("{where_}/{prefix}"), Extra { kind: ExtraKind::Group, attrs: AttrMap::new(), value: None });
    }
    for m in members {
        let rel = if prefix.is_empty() { m.clone() } else { format!("{prefix}/{m}") };
        let full = format!("{where_}/{rel}");
        if let Ok(ds) = g.dataset(&m) {
            let numeric = ds.dtype().and_then(|t| t.to_descriptor()).ok().as_ref().and_then(dtype_of).is_some();
            let required = REQUIRED.iter().any(|r| r.0 == rel);
            if required || (numeric && !ds.is_scalar()) {
                let attrs = read_attrs(path, &ds, &full)?;
                if !attrs.is_empty() {
                    extra.insert(full, Extra { kind: ExtraKind::Dataset, attrs, value: None });
                }
                out.push((rel, ds));
            } else {
                extra.insert(full.clone(), extra_dataset(path, &ds, &full)?);
            }
        } else if let Ok(sub) = g.group(&m) {
            let attrs = read_attrs(path, &sub, &full)?;
            if !attrs.is_empty() {
                extra.insert(full.clone(), Extra { kind: ExtraKind::Group, attrs, value: None });
            }
            collect_datasets(path, &sub, &rel, where_, out, extra)?;
        } else {
            return Err(key_err(path, full, "is neither a group nor a dataset"));
        }
    }
    Ok(())
}

/// An open source file, for the streaming phase.
pub struct Source {
    file: hdf5::File,
}

impl Source {
    pub fn open(plan: &Plan) -> Result<Source, LiberoError> {
        let file = hdf5::File::open(&plan.path)
            .map_err(|e| LiberoError::Open(plan.path.clone(), first_line(&e.to_string())))?;
        Ok(Source { file })
    }

    /// Reads every array of one demo (in `plan.keys` order), refusing NaN and infinities.
    pub fn read_demo(&self, plan: &Plan, demo: &DemoPlan) -> Result<Vec<Array>, LiberoError> {
        let mut out = Vec::with_capacity(plan.keys.len());
        for k in &plan.keys {
            let full = format!("data/{}/{}", demo.name, k.key);
            let ds = self.file.dataset(&full).map_err(|e| key_err(&plan.path, &full, e.to_string()))?;
            let data = read_bytes(&ds, k.dtype)
                .map_err(|e| key_err(&plan.path, &full, format!("cannot read: {}", first_line(&e.to_string()))))?;
            let mut shape = vec![demo.num_steps];
            shape.extend_from_slice(&k.shape);
            let a = Array::new(k.dtype, shape, data);
            if let Some(i) = a.first_non_finite() {
                let row = k.shape.iter().product::<usize>().max(1);
                return Err(key_err(&plan.path, &full, format!("NaN or infinite value at step {}", i / row)));
            }
            out.push(a);
        }
        Ok(out)
    }
}
