//! Writes a prepared file back as a LIBERO HDF5 file: the same groups, datasets,
//! dtypes, shapes, values and attributes as the source it was converted from.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use hdf5::types::{FixedAscii, FixedUnicode, TypeDescriptor, VarLenAscii, VarLenUnicode};

use crate::format::attrs::{self, Attr, AttrMap, Charset};
use crate::format::dtype::{Array, DType};
use crate::format::meta;
use crate::format::reader::{PreparedFile, ReadError};
use crate::libero::{Extra, ExtraKind, ExtraMap, MAX_FIXED_STRING};

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error("{0}: {1}")]
    Write(PathBuf, String),
}

macro_rules! by_dtype {
    ($dtype:expr, $t:ident => $body:expr) => {
        match $dtype {
            DType::Uint8 => {
                type $t = u8;
                $body
            }
            DType::Int8 => {
                type $t = i8;
                $body
            }
            DType::Uint16 => {
                type $t = u16;
                $body
            }
            DType::Int16 => {
                type $t = i16;
                $body
            }
            DType::Uint32 => {
                type $t = u32;
                $body
            }
            DType::Int32 => {
                type $t = i32;
                $body
            }
            DType::Uint64 => {
                type $t = u64;
                $body
            }
            DType::Int64 => {
                type $t = i64;
                $body
            }
            DType::Float32 => {
                type $t = f32;
                $body
            }
            DType::Float64 => {
                type $t = f64;
                $body
            }
        }
    };
}

fn attr_map(file: &PreparedFile, name: &str) -> Result<AttrMap, ExportError> {
    let Some(m) = file.metadata(name) else { return Ok(AttrMap::new()) };
    m.iter()
        .map(|(k, v)| {
            serde_json::from_str::<Attr>(v).map(|a| (k.clone(), a)).map_err(|e| {
                ExportError::Read(ReadError::Format(
                    file.path().into(),
                    format!("metadata `{name}`, attribute `{k}`: {e}"),
                ))
            })
        })
        .collect()
}

/// Where a value goes: an attribute of an object, or a dataset in a group.
enum Target<'a> {
    Attr(&'a hdf5::Location),
    Dataset(&'a hdf5::Group),
}

impl Target<'_> {
    /// Creates the attribute or dataset `name` of element type `T` and shape `shape`.
    fn create<T: hdf5::H5Type>(&self, name: &str, shape: Vec<usize>) -> hdf5::Result<hdf5::Container> {
        self.create_as(name, T::type_descriptor(), shape)
    }

    fn create_as(&self, name: &str, desc: TypeDescriptor, shape: Vec<usize>) -> hdf5::Result<hdf5::Container> {
        Ok(match self {
            Target::Attr(loc) => (*loc.new_attr_builder().empty_as(desc).shape(shape).create(name)?).clone(),
            Target::Dataset(g) => (*g.new_dataset_builder().empty_as(desc).shape(shape).create(name)?).clone(),
        })
    }
}

/// Writes one typed value (attribute or dataset) with its exact type, shape and value.
fn write_value(at: Target, name: &str, a: &Attr) -> Result<(), String> {
    let e = |err: hdf5::Error| err.to_string();
    match a {
        Attr::Utf8 { value } => {
            let v = VarLenUnicode::from_str(value).map_err(|err| err.to_string())?;
            at.create::<VarLenUnicode>(name, vec![]).and_then(|c| c.write_scalar(&v)).map_err(e)?;
        }
        Attr::Ascii { value } => {
            let v = VarLenAscii::from_ascii(value).map_err(|err| err.to_string())?;
            at.create::<VarLenAscii>(name, vec![]).and_then(|c| c.write_scalar(&v)).map_err(e)?;
        }
        Attr::Strings(s) => {
            let values = s.values()?;
            let shape = s.shape.clone();
            match (s.charset, s.size) {
                (Charset::Utf8, None) => {
                    let v: Vec<VarLenUnicode> = values
                        .iter()
                        .map(|x| VarLenUnicode::from_str(x))
                        .collect::<Result<_, _>>()
                        .map_err(|x| x.to_string())?;
                    at.create::<VarLenUnicode>(name, shape).and_then(|c| c.write_raw(v.as_slice())).map_err(e)?;
                }
                (Charset::Ascii, None) => {
                    let v: Vec<VarLenAscii> = values
                        .iter()
                        .map(VarLenAscii::from_ascii)
                        .collect::<Result<_, _>>()
                        .map_err(|x| x.to_string())?;
                    at.create::<VarLenAscii>(name, shape).and_then(|c| c.write_raw(v.as_slice())).map_err(e)?;
                }
                (Charset::Utf8, Some(n)) => {
                    let v: Vec<FixedUnicode<MAX_FIXED_STRING>> = values
                        .iter()
                        .map(|x| FixedUnicode::from_str(x))
                        .collect::<Result<_, _>>()
                        .map_err(|x| x.to_string())?;
                    at.create_as(name, TypeDescriptor::FixedUnicode(n), shape)
                        .and_then(|c| c.write_raw(v.as_slice()))
                        .map_err(e)?;
                }
                (Charset::Ascii, Some(n)) => {
                    let v: Vec<FixedAscii<MAX_FIXED_STRING>> = values
                        .iter()
                        .map(FixedAscii::from_ascii)
                        .collect::<Result<_, _>>()
                        .map_err(|x| x.to_string())?;
                    at.create_as(name, TypeDescriptor::FixedAscii(n), shape)
                        .and_then(|c| c.write_raw(v.as_slice()))
                        .map_err(e)?;
                }
            }
        }
        Attr::Numeric(_) => {
            let arr = a.to_array()?.ok_or("unreachable")?;
            let c = by_dtype!(arr.dtype, T => at.create::<T>(name, arr.shape.clone())).map_err(e)?;
            write_raw(&c, &arr).map_err(e)?;
        }
    }
    Ok(())
}

fn write_attrs(loc: &hdf5::Location, map: &AttrMap) -> Result<(), String> {
    for (name, a) in map {
        write_value(Target::Attr(loc), name, a).map_err(|e| format!("attribute `{name}`: {e}"))?;
    }
    Ok(())
}

fn extra_map(file: &PreparedFile) -> Result<ExtraMap, ExportError> {
    let Some(m) = file.metadata(meta::HDF5_EXTRA) else { return Ok(ExtraMap::new()) };
    m.iter()
        .map(|(k, v)| {
            serde_json::from_str::<Extra>(v).map(|x| (k.clone(), x)).map_err(|e| {
                ExportError::Read(ReadError::Format(
                    file.path().into(),
                    format!("metadata `{}`, entry `{k}`: {e}", meta::HDF5_EXTRA),
                ))
            })
        })
        .collect()
}

fn write_raw(c: &hdf5::Container, a: &Array) -> hdf5::Result<()> {
    by_dtype!(a.dtype, T => {
        let v: Vec<T> = bytemuck::pod_collect_to_vec(&a.data);
        c.write_raw(v.as_slice())
    })
}

fn group_for<'g>(
    root: &hdf5::Group,
    path: &str,
    cache: &'g mut Vec<(String, hdf5::Group)>,
) -> hdf5::Result<&'g hdf5::Group> {
    if let Some(i) = cache.iter().position(|(p, _)| p == path) {
        return Ok(&cache[i].1);
    }
    let g = match path.rsplit_once('/') {
        None => {
            if root.link_exists(path) {
                root.group(path)?
            } else {
                root.create_group(path)?
            }
        }
        Some((parent, leaf)) => {
            let p = group_for(root, parent, cache)?.clone();
            if p.link_exists(leaf) {
                p.group(leaf)?
            } else {
                p.create_group(leaf)?
            }
        }
    };
    cache.push((path.to_string(), g));
    Ok(&cache.last().expect("just pushed").1)
}

/// Exports `file` to the HDF5 file `out` (written under a temporary name, then renamed).
/// The temporary is a file in a locked temporary folder: HDF5 takes its own lock on the
/// files it writes.
pub fn export(file: &PreparedFile, out: &Path) -> Result<(), ExportError> {
    let dir = crate::atomic::parent_dir(out);
    let werr = |e: std::io::Error| ExportError::Write(out.into(), e.to_string());
    let tmp = crate::atomic::temp_dir(dir, ".dmpel-export-", ".tmp").map_err(werr)?;
    let staged = tmp.path().join("export.hdf5");
    write_hdf5(file, &staged).map_err(|m| ExportError::Write(out.into(), m))?;
    std::fs::rename(&staged, out).map_err(werr)?;
    Ok(())
}

fn write_hdf5(file: &PreparedFile, path: &Path) -> Result<(), String> {
    let root_attrs = attr_map(file, meta::HDF5_ROOT_ATTRS).map_err(|e| e.to_string())?;
    let data_attrs = attr_map(file, meta::HDF5_DATA_ATTRS).map_err(|e| e.to_string())?;
    let h5 = hdf5::File::create(path).map_err(|e| e.to_string())?;
    write_attrs(&h5, &root_attrs)?;
    let data = h5.create_group("data").map_err(|e| e.to_string())?;
    write_attrs(&data, &data_attrs).map_err(|e| format!("data: {e}"))?;
    let keys: Vec<&str> = file.keys().iter().map(|k| k.key.as_str()).collect();
    for (ep, info) in file.episodes().iter().enumerate() {
        let marker = file.episode_marker(ep).map_err(|e| e.to_string())?;
        let demo_attrs = attrs::from_json(&marker.attributes).map_err(|e| format!("{}: attributes: {e}", info.name))?;
        let arrays = file.read_episode(ep, &keys).map_err(|e| e.to_string())?;
        let g = data.create_group(&info.name).map_err(|e| e.to_string())?;
        let mut groups = Vec::new();
        for (k, a) in file.keys().iter().zip(&arrays) {
            let (parent, leaf) = match k.key.rsplit_once('/') {
                Some((p, l)) => (Some(p), l),
                None => (None, k.key.as_str()),
            };
            let at = match parent {
                Some(p) => group_for(&g, p, &mut groups).map_err(|e| e.to_string())?.clone(),
                None => g.clone(),
            };
            let ds = by_dtype!(a.dtype, T => at.new_dataset::<T>().shape(a.shape.clone()).create(leaf))
                .map_err(|e| format!("{}/{}: {e}", info.name, k.key))?;
            write_raw(&ds, a).map_err(|e| format!("{}/{}: {e}", info.name, k.key))?;
        }
        write_attrs(&g, &demo_attrs).map_err(|e| format!("{}: {e}", info.name))?;
    }
    write_extra(&h5, &extra_map(file).map_err(|e| e.to_string())?)?;
    h5.close().map_err(|e| e.to_string())?;
    Ok(())
}

/// Writes back what the source held beyond LIBERO's layout: groups, datasets kept as
/// metadata, and the attributes of objects whose values are channels. Parents sort
/// before their children.
fn write_extra(h5: &hdf5::File, extra: &ExtraMap) -> Result<(), String> {
    let root: &hdf5::Group = h5;
    for (path, x) in extra {
        let err = |e: String| format!("{path}: {e}");
        let (parent, leaf) = match path.rsplit_once('/') {
            Some((p, l)) => (root.group(p).map_err(|e| err(e.to_string()))?, l),
            None => (root.clone(), path.as_str()),
        };
        let h5err = |e: hdf5::Error| err(e.to_string());
        match (x.kind, &x.value) {
            (ExtraKind::Group, _) => {
                let g = if parent.link_exists(leaf) { parent.group(leaf) } else { parent.create_group(leaf) };
                let g = g.map_err(h5err)?;
                write_attrs(&g, &x.attrs).map_err(err)?;
            }
            (ExtraKind::Dataset, value) => {
                if let Some(v) = value {
                    write_value(Target::Dataset(&parent), leaf, v).map_err(err)?;
                }
                let ds = parent.dataset(leaf).map_err(h5err)?;
                write_attrs(&ds, &x.attrs).map_err(err)?;
            }
        }
    }
    Ok(())
}
