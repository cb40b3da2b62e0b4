//! Writes a prepared file back as a LIBERO HDF5 file: the same groups, datasets,
//! dtypes, shapes, values and attributes as the source it was converted from.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use hdf5::types::{VarLenAscii, VarLenUnicode};

use crate::format::attrs::{self, Attr, AttrMap};
use crate::format::dtype::{Array, DType};
use crate::format::meta;
use crate::format::reader::{PreparedFile, ReadError};

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error("{0}: {1}")]
    Write(PathBuf, String),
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

fn write_attrs(loc: &hdf5::Location, map: &AttrMap) -> Result<(), String> {
    for (name, a) in map {
        let e = |err: hdf5::Error| format!("attribute `{name}`: {err}");
        match a {
            Attr::Utf8 { value } => {
                let v = VarLenUnicode::from_str(value).map_err(|err| format!("attribute `{name}`: {err}"))?;
                loc.new_attr::<VarLenUnicode>()
                    .shape(())
                    .create(name.as_str())
                    .and_then(|x| x.write_scalar(&v))
                    .map_err(e)?;
            }
            Attr::Ascii { value } => {
                let v = VarLenAscii::from_ascii(value).map_err(|err| format!("attribute `{name}`: {err}"))?;
                loc.new_attr::<VarLenAscii>()
                    .shape(())
                    .create(name.as_str())
                    .and_then(|x| x.write_scalar(&v))
                    .map_err(e)?;
            }
            Attr::Numeric(_) => {
                let arr = a.to_array().map_err(|err| format!("attribute `{name}`: {err}"))?.ok_or("unreachable")?;
                let attr = new_attr(loc, arr.dtype, arr.shape.clone(), name).map_err(e)?;
                write_raw(&attr, &arr).map_err(e)?;
            }
        }
    }
    Ok(())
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

fn new_attr(loc: &hdf5::Location, dtype: DType, shape: Vec<usize>, name: &str) -> hdf5::Result<hdf5::Attribute> {
    by_dtype!(dtype, T => loc.new_attr::<T>().shape(shape).create(name))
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
pub fn export(file: &PreparedFile, out: &Path) -> Result<(), ExportError> {
    let dir = out.parent().unwrap_or(Path::new("."));
    let tmp = tempfile::Builder::new()
        .prefix(".dmpel-export-")
        .suffix(".hdf5.tmp")
        .tempfile_in(dir)
        .map_err(|e| ExportError::Write(out.into(), e.to_string()))?;
    write_hdf5(file, tmp.path()).map_err(|m| ExportError::Write(out.into(), m))?;
    tmp.persist(out).map_err(|e| ExportError::Write(out.into(), e.error.to_string()))?;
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
    h5.close().map_err(|e| e.to_string())?;
    Ok(())
}
