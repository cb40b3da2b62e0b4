//! Source attributes (HDF5 attributes, LeRobot metadata) as typed JSON, so that an
//! export writes them back with their exact type, shape and value.
//!
//! `{"type": "utf8", "value": "..."}` for a variable-length UTF-8 string,
//! `{"type": "ascii", "value": "..."}` for a variable-length ASCII string,
//! `{"type": "float64", "shape": [3], "value": [0.1, 0.2, 0.3]}` for numbers (a bare
//! number when `shape` is `[]`). Floats are written as the shortest decimal that parses
//! back to the same bit pattern, so the round trip is exact for finite values.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::dtype::{Array, DType};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type")]
pub enum Attr {
    #[serde(rename = "utf8")]
    Utf8 { value: String },
    #[serde(rename = "ascii")]
    Ascii { value: String },
    /// Strings that are not one variable-length string: arrays, and fixed-length strings.
    #[serde(rename = "strings")]
    Strings(StringsAttr),
    #[serde(untagged)]
    Numeric(NumericAttr),
}

/// `{"type": "strings", "charset": "ascii", "size": 8, "shape": [3], "value": [...]}`:
/// `size` is the fixed length in bytes (null-padded, h5py's `S8`), absent for
/// variable-length strings; `value` is a bare string when `shape` is `[]`, else a flat
/// list in C order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StringsAttr {
    pub charset: Charset,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub size: Option<usize>,
    pub shape: Vec<usize>,
    pub value: Value,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Charset {
    Ascii,
    Utf8,
}

impl StringsAttr {
    pub fn new(charset: Charset, size: Option<usize>, shape: Vec<usize>, mut values: Vec<String>) -> StringsAttr {
        let value = if shape.is_empty() && values.len() == 1 {
            Value::String(values.pop().unwrap_or_default())
        } else {
            Value::Array(values.into_iter().map(Value::String).collect())
        };
        StringsAttr { charset, size, shape, value }
    }

    /// The elements in C order, checked against the shape and the fixed size.
    pub fn values(&self) -> Result<Vec<&str>, String> {
        let values: Vec<&str> = match (&self.value, self.shape.is_empty()) {
            (Value::String(s), true) => vec![s.as_str()],
            (Value::Array(vs), false) => {
                vs.iter().map(|v| v.as_str().ok_or_else(|| format!("{v} is not a string"))).collect::<Result<_, _>>()?
            }
            _ => return Err("string value does not match its shape".into()),
        };
        let count: usize = self.shape.iter().product();
        if values.len() != count {
            return Err(format!("shape {:?} but {} values", self.shape, values.len()));
        }
        for v in &values {
            if self.charset == Charset::Ascii && !v.is_ascii() {
                return Err(format!("{v:?} is not ASCII"));
            }
            if self.size.is_some_and(|n| v.len() > n) {
                return Err(format!("{v:?} is longer than the fixed size {}", self.size.unwrap_or(0)));
            }
        }
        Ok(values)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NumericAttr {
    #[serde(rename = "type")]
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub value: Value,
}

/// Attributes of one source object, sorted by name.
pub type AttrMap = BTreeMap<String, Attr>;

impl Attr {
    /// A numeric attribute from an array (shape `[]` for a scalar).
    pub fn from_array(a: &Array) -> Result<Attr, String> {
        if let Some(i) = a.first_non_finite() {
            return Err(format!("element {i} is NaN or infinite"));
        }
        let values: Vec<Value> = match a.dtype {
            DType::Float32 | DType::Float64 => a.to_f64().into_iter().map(Value::from).collect(),
            DType::Uint64 => a.data.chunks_exact(8).map(|c| Value::from(u64::from_le_bytes(arr8(c)))).collect(),
            DType::Int64 => a.data.chunks_exact(8).map(|c| Value::from(i64::from_le_bytes(arr8(c)))).collect(),
            _ => a.to_f64().into_iter().map(|v| Value::from(v as i64)).collect(),
        };
        let value =
            if a.shape.is_empty() { values.into_iter().next().unwrap_or(Value::Null) } else { Value::Array(values) };
        Ok(Attr::Numeric(NumericAttr { dtype: a.dtype, shape: a.shape.clone(), value }))
    }

    /// The numeric value back as an array; `None` for strings.
    pub fn to_array(&self) -> Result<Option<Array>, String> {
        let Attr::Numeric(n) = self else { return Ok(None) };
        let values: Vec<&Value> = match (&n.value, n.shape.is_empty()) {
            (v, true) => vec![v],
            (Value::Array(vs), false) => vs.iter().collect(),
            _ => return Err("array attribute whose value is not a list".into()),
        };
        let count: usize = n.shape.iter().product();
        if values.len() != count {
            return Err(format!("shape {:?} but {} values", n.shape, values.len()));
        }
        let mut data = Vec::with_capacity(count * n.dtype.size());
        for v in values {
            push_value(&mut data, n.dtype, v).ok_or_else(|| format!("{v} is not a valid {}", n.dtype))?;
        }
        Ok(Some(Array::new(n.dtype, n.shape.clone(), data)))
    }

    /// The string value, for string attributes.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Attr::Utf8 { value } | Attr::Ascii { value } => Some(value),
            Attr::Strings(_) | Attr::Numeric(_) => None,
        }
    }
}

fn arr8(c: &[u8]) -> [u8; 8] {
    let mut b = [0u8; 8];
    b.copy_from_slice(c);
    b
}

fn push_value(out: &mut Vec<u8>, dtype: DType, v: &Value) -> Option<()> {
    match dtype {
        DType::Float64 => out.extend_from_slice(&v.as_f64()?.to_le_bytes()),
        DType::Float32 => out.extend_from_slice(&(v.as_f64()? as f32).to_le_bytes()),
        DType::Uint64 => out.extend_from_slice(&v.as_u64()?.to_le_bytes()),
        DType::Int64 => out.extend_from_slice(&v.as_i64()?.to_le_bytes()),
        DType::Uint32 => out.extend_from_slice(&u32::try_from(v.as_u64()?).ok()?.to_le_bytes()),
        DType::Int32 => out.extend_from_slice(&i32::try_from(v.as_i64()?).ok()?.to_le_bytes()),
        DType::Uint16 => out.extend_from_slice(&u16::try_from(v.as_u64()?).ok()?.to_le_bytes()),
        DType::Int16 => out.extend_from_slice(&i16::try_from(v.as_i64()?).ok()?.to_le_bytes()),
        DType::Uint8 => out.push(u8::try_from(v.as_u64()?).ok()?),
        DType::Int8 => out.extend_from_slice(&i8::try_from(v.as_i64()?).ok()?.to_le_bytes()),
    }
    Some(())
}

/// Serialises an attribute map (sorted, so the output is deterministic).
pub fn to_json(map: &AttrMap) -> String {
    serde_json::to_string(map).unwrap_or_else(|_| "{}".into())
}

pub fn from_json(s: &str) -> Result<AttrMap, serde_json::Error> {
    serde_json::from_str(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f64s(v: &[f64]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    #[test]
    fn numeric_attrs_round_trip_exactly() {
        let tricky = [0.1, 1.0 / 3.0, -2.5e-300, 123456789.12345679, f64::MIN_POSITIVE];
        let arrays = [
            Array::new(DType::Float64, vec![5], f64s(&tricky)),
            Array::new(DType::Int64, vec![], i64::MIN.to_le_bytes().to_vec()),
            Array::new(DType::Uint64, vec![], u64::MAX.to_le_bytes().to_vec()),
            Array::new(DType::Float32, vec![1], 0.1f32.to_le_bytes().to_vec()),
            Array::new(DType::Int8, vec![2], vec![0xff, 0x7f]),
        ];
        for a in arrays {
            let attr = Attr::from_array(&a).expect("finite");
            let mut map = AttrMap::new();
            map.insert("x".into(), attr);
            map.insert("s".into(), Attr::Utf8 { value: "é \"q\"".into() });
            let names = vec!["demo_0".to_string(), "demo_1".into()];
            map.insert("f".into(), Attr::Strings(StringsAttr::new(Charset::Ascii, Some(8), vec![2], names)));
            map.insert("u".into(), Attr::Strings(StringsAttr::new(Charset::Utf8, None, vec![], vec!["ü".into()])));
            let back = from_json(&to_json(&map)).expect("json");
            assert_eq!(back, map);
            assert_eq!(back["x"].to_array().expect("array"), Some(a));
            assert_eq!(back["s"].as_str(), Some("é \"q\""));
        }
    }

    #[test]
    fn nan_attr_is_refused() {
        let a = Array::new(DType::Float64, vec![], f64s(&[f64::NAN]));
        assert!(Attr::from_array(&a).is_err());
    }
}
