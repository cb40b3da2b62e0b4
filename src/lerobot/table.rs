//! Parquet files (LeRobot's frames, episodes and tasks) read into plain columns.

use std::collections::BTreeMap;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int16Type, Int32Type, Int64Type, Int8Type, UInt16Type, UInt32Type, UInt64Type, UInt8Type,
};
use arrow_array::{Array as _, ArrayRef};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;

use crate::format::dtype::DType;

/// One column, all rows.
#[derive(Clone, Debug, PartialEq)]
pub enum Column {
    /// Numbers: `width` per row (1 for a scalar column, the list length for a list
    /// column), little-endian, row after row. Booleans are uint8 0/1.
    Num {
        dtype: DType,
        width: usize,
        data: Vec<u8>,
    },
    Str(Vec<String>),
    StrList(Vec<Vec<String>>),
    /// Binary values, or the `bytes` field of a `{bytes, path}` struct (LeRobot's images).
    Bytes(Vec<Vec<u8>>),
}

impl Column {
    pub fn describe(&self) -> String {
        match self {
            Column::Num { dtype, width: 1, .. } => dtype.name().to_string(),
            Column::Num { dtype, width, .. } => format!("list of {width} {dtype}"),
            Column::Str(_) => "string".into(),
            Column::StrList(_) => "list of strings".into(),
            Column::Bytes(_) => "binary".into(),
        }
    }

    /// Integer values of a scalar integer column.
    pub fn ints(&self) -> Option<Vec<i64>> {
        match self {
            Column::Num { dtype, width: 1, data } if !dtype.is_float() => Some(match dtype.size() {
                8 => data.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect(),
                _ => crate::format::dtype::Array::new(*dtype, vec![data.len() / dtype.size()], data.clone())
                    .to_f64()
                    .into_iter()
                    .map(|v| v as i64)
                    .collect(),
            }),
            _ => None,
        }
    }

    /// Float values of a scalar numeric column.
    pub fn floats(&self) -> Option<Vec<f64>> {
        match self {
            Column::Num { dtype, width: 1, data } => {
                Some(crate::format::dtype::Array::new(*dtype, vec![data.len() / dtype.size()], data.clone()).to_f64())
            }
            _ => None,
        }
    }
}

/// Some columns of a parquet file.
#[derive(Debug, Default)]
pub struct Table {
    pub rows: usize,
    pub columns: BTreeMap<String, Column>,
}

impl Table {
    pub fn get(&self, name: &str) -> Result<&Column, String> {
        self.columns.get(name).ok_or_else(|| format!("has no column `{name}`"))
    }
}

/// Names of the top-level columns of a parquet file.
pub fn column_names(path: &Path) -> Result<Vec<String>, String> {
    let f = std::fs::File::open(path).map_err(|e| format!("cannot open: {e}"))?;
    let b = ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| format!("not a readable parquet file: {e}"))?;
    Ok(b.schema().fields().iter().map(|f| f.name().clone()).collect())
}

/// Reads the named columns (all of them must exist). `None`: every column.
pub fn read(path: &Path, names: Option<&[&str]>) -> Result<Table, String> {
    let f = std::fs::File::open(path).map_err(|e| format!("cannot open: {e}"))?;
    let b = ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| format!("not a readable parquet file: {e}"))?;
    let schema = b.schema().clone();
    let wanted: Vec<String> = match names {
        Some(n) => n.iter().map(|s| s.to_string()).collect(),
        None => schema.fields().iter().map(|f| f.name().clone()).collect(),
    };
    let mut roots = Vec::with_capacity(wanted.len());
    for n in &wanted {
        roots.push(schema.index_of(n).map_err(|_| format!("has no column `{n}`"))?);
    }
    let mask = ProjectionMask::roots(b.parquet_schema(), roots);
    let reader = b.with_projection(mask).build().map_err(|e| format!("cannot read: {e}"))?;
    let mut table = Table::default();
    for batch in reader {
        let batch = batch.map_err(|e| format!("cannot read: {e}"))?;
        table.rows += batch.num_rows();
        for n in &wanted {
            let a = batch.column_by_name(n).ok_or_else(|| format!("has no column `{n}`"))?;
            let col = convert(a).map_err(|m| format!("column `{n}`: {m}"))?;
            match table.columns.get_mut(n) {
                None => {
                    table.columns.insert(n.clone(), col);
                }
                Some(prev) => append(prev, col).map_err(|m| format!("column `{n}`: {m}"))?,
            }
        }
    }
    for n in &wanted {
        if !table.columns.contains_key(n) {
            // An empty file: an empty column of the schema's type.
            let dt = schema.field_with_name(n).map(|f| f.data_type().clone()).unwrap_or(DataType::Null);
            let empty = arrow_array::new_empty_array(&dt);
            table.columns.insert(n.clone(), convert(&empty).map_err(|m| format!("column `{n}`: {m}"))?);
        }
    }
    Ok(table)
}

fn append(prev: &mut Column, next: Column) -> Result<(), String> {
    match (prev, next) {
        (Column::Num { dtype, width, data }, Column::Num { dtype: d2, width: w2, data: more })
            if *dtype == d2 && (*width == w2 || more.is_empty()) =>
        {
            data.extend(more);
        }
        (Column::Str(a), Column::Str(b)) => a.extend(b),
        (Column::StrList(a), Column::StrList(b)) => a.extend(b),
        (Column::Bytes(a), Column::Bytes(b)) => a.extend(b),
        (p, n) => return Err(format!("changes type between row groups ({} then {})", p.describe(), n.describe())),
    }
    Ok(())
}

/// Little-endian bytes of a primitive array (no nulls), and its dtype.
fn primitive(a: &ArrayRef) -> Result<Option<(DType, Vec<u8>)>, String> {
    macro_rules! prim {
        ($t:ty, $d:expr) => {
            if let Some(p) = a.as_primitive_opt::<$t>() {
                return Ok(Some(($d, p.values().iter().flat_map(|v| v.to_le_bytes()).collect())));
            }
        };
    }
    if a.null_count() > 0 {
        return Err(format!("holds {} null values", a.null_count()));
    }
    prim!(Float32Type, DType::Float32);
    prim!(Float64Type, DType::Float64);
    prim!(Int64Type, DType::Int64);
    prim!(Int32Type, DType::Int32);
    prim!(Int16Type, DType::Int16);
    prim!(Int8Type, DType::Int8);
    prim!(UInt8Type, DType::Uint8);
    prim!(UInt16Type, DType::Uint16);
    prim!(UInt32Type, DType::Uint32);
    prim!(UInt64Type, DType::Uint64);
    if let Some(b) = a.as_boolean_opt() {
        return Ok(Some((DType::Uint8, b.values().iter().map(u8::from).collect())));
    }
    Ok(None)
}

fn strings(a: &ArrayRef) -> Option<Vec<String>> {
    if let Some(s) = a.as_string_opt::<i32>() {
        return Some(s.iter().map(|v| v.unwrap_or_default().to_string()).collect());
    }
    if let Some(s) = a.as_string_opt::<i64>() {
        return Some(s.iter().map(|v| v.unwrap_or_default().to_string()).collect());
    }
    a.as_string_view_opt().map(|s| s.iter().map(|v| v.unwrap_or_default().to_string()).collect())
}

fn binaries(a: &ArrayRef) -> Option<Vec<Vec<u8>>> {
    if let Some(s) = a.as_binary_opt::<i32>() {
        return Some(s.iter().map(|v| v.unwrap_or_default().to_vec()).collect());
    }
    if let Some(s) = a.as_binary_opt::<i64>() {
        return Some(s.iter().map(|v| v.unwrap_or_default().to_vec()).collect());
    }
    a.as_binary_view_opt().map(|s| s.iter().map(|v| v.unwrap_or_default().to_vec()).collect())
}

/// A list column as (row lengths, flat child values).
fn list_parts(a: &ArrayRef) -> Option<(Vec<usize>, ArrayRef)> {
    if let Some(l) = a.as_list_opt::<i32>() {
        let off = l.value_offsets();
        let lens = off.windows(2).map(|w| (w[1] - w[0]) as usize).collect();
        let start = off[0] as usize;
        let end = *off.last().unwrap_or(&off[0]) as usize;
        return Some((lens, l.values().slice(start, end - start)));
    }
    if let Some(l) = a.as_list_opt::<i64>() {
        let off = l.value_offsets();
        let lens = off.windows(2).map(|w| (w[1] - w[0]) as usize).collect();
        let start = off[0] as usize;
        let end = *off.last().unwrap_or(&off[0]) as usize;
        return Some((lens, l.values().slice(start, end - start)));
    }
    if let Some(l) = a.as_fixed_size_list_opt() {
        let n = l.value_length() as usize;
        let start = l.offset() * n;
        return Some((vec![n; l.len()], l.values().slice(start, l.len() * n)));
    }
    None
}

fn convert(a: &ArrayRef) -> Result<Column, String> {
    if let Some((dtype, data)) = primitive(a)? {
        return Ok(Column::Num { dtype, width: 1, data });
    }
    if a.null_count() > 0 {
        return Err(format!("holds {} null values", a.null_count()));
    }
    if let Some(s) = strings(a) {
        return Ok(Column::Str(s));
    }
    if let Some(b) = binaries(a) {
        return Ok(Column::Bytes(b));
    }
    if let Some(s) = a.as_struct_opt() {
        if let Some(bytes) = s.column_by_name("bytes") {
            if bytes.null_count() > 0 {
                return Err("image struct has rows without bytes (images stored by path are not supported)".into());
            }
            if let Some(b) = binaries(bytes) {
                return Ok(Column::Bytes(b));
            }
        }
        return Err(format!("unsupported struct type {}", a.data_type()));
    }
    if let Some((lens, child)) = list_parts(a) {
        if let Some(s) = strings(&child) {
            let mut it = s.into_iter();
            return Ok(Column::StrList(lens.iter().map(|&n| it.by_ref().take(n).collect()).collect()));
        }
        if let Some((dtype, data)) = primitive(&child).map_err(|m| format!("list values: {m}"))? {
            let width = lens.first().copied().unwrap_or(0);
            if let Some((i, n)) = lens.iter().enumerate().find(|(_, &n)| n != width) {
                return Err(format!("row {i} has {n} values, row 0 has {width} (lists must be of one length)"));
            }
            return Ok(Column::Num { dtype, width, data });
        }
        return Err(format!("unsupported list type {} (only lists of numbers or strings)", a.data_type()));
    }
    Err(format!("unsupported type {}", a.data_type()))
}
