//! Element types of the arrays the format carries, and owned n-d arrays of them.

use serde::{Deserialize, Serialize};

/// The numeric element types a source array may have. Names follow numpy.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    Uint8,
    Int8,
    Uint16,
    Int16,
    Uint32,
    Int32,
    Uint64,
    Int64,
    Float32,
    Float64,
}

impl DType {
    pub const ALL: [DType; 10] = [
        DType::Uint8,
        DType::Int8,
        DType::Uint16,
        DType::Int16,
        DType::Uint32,
        DType::Int32,
        DType::Uint64,
        DType::Int64,
        DType::Float32,
        DType::Float64,
    ];

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::Uint8 | DType::Int8 => 1,
            DType::Uint16 | DType::Int16 => 2,
            DType::Uint32 | DType::Int32 | DType::Float32 => 4,
            DType::Uint64 | DType::Int64 | DType::Float64 => 8,
        }
    }

    /// numpy's name of the type (`float64`, `uint8`, ...).
    pub fn name(self) -> &'static str {
        match self {
            DType::Uint8 => "uint8",
            DType::Int8 => "int8",
            DType::Uint16 => "uint16",
            DType::Int16 => "int16",
            DType::Uint32 => "uint32",
            DType::Int32 => "int32",
            DType::Uint64 => "uint64",
            DType::Int64 => "int64",
            DType::Float32 => "float32",
            DType::Float64 => "float64",
        }
    }

    pub fn from_name(name: &str) -> Option<DType> {
        DType::ALL.into_iter().find(|d| d.name() == name)
    }

    /// The ros2msg primitive type of one element.
    pub fn ros_type(self) -> &'static str {
        // numpy and ros2msg agree on every name we use.
        self.name()
    }

    pub fn is_float(self) -> bool {
        matches!(self, DType::Float32 | DType::Float64)
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// An owned n-d array: little-endian element bytes in C order.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl Array {
    pub fn new(dtype: DType, shape: Vec<usize>, data: Vec<u8>) -> Array {
        debug_assert_eq!(shape.iter().product::<usize>() * dtype.size(), data.len());
        Array { dtype, shape, data }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Elements converted to f32 (lossy for 64-bit types), the learner's working type.
    pub fn to_f32(&self) -> Vec<f32> {
        match self.dtype {
            DType::Float32 => le_chunks::<4>(&self.data).map(f32::from_le_bytes).collect(),
            DType::Float64 => le_chunks::<8>(&self.data).map(|b| f64::from_le_bytes(b) as f32).collect(),
            _ => self.to_f64().into_iter().map(|v| v as f32).collect(),
        }
    }

    /// Elements converted to f64 (lossy only for 64-bit integers beyond 2^53).
    pub fn to_f64(&self) -> Vec<f64> {
        let d = &self.data;
        match self.dtype {
            DType::Uint8 => d.iter().map(|&v| v as f64).collect(),
            DType::Int8 => d.iter().map(|&v| v as i8 as f64).collect(),
            DType::Uint16 => le_chunks::<2>(d).map(|b| u16::from_le_bytes(b) as f64).collect(),
            DType::Int16 => le_chunks::<2>(d).map(|b| i16::from_le_bytes(b) as f64).collect(),
            DType::Uint32 => le_chunks::<4>(d).map(|b| u32::from_le_bytes(b) as f64).collect(),
            DType::Int32 => le_chunks::<4>(d).map(|b| i32::from_le_bytes(b) as f64).collect(),
            DType::Uint64 => le_chunks::<8>(d).map(|b| u64::from_le_bytes(b) as f64).collect(),
            DType::Int64 => le_chunks::<8>(d).map(|b| i64::from_le_bytes(b) as f64).collect(),
            DType::Float32 => le_chunks::<4>(d).map(|b| f32::from_le_bytes(b) as f64).collect(),
            DType::Float64 => le_chunks::<8>(d).map(f64::from_le_bytes).collect(),
        }
    }

    /// Index of the first element that is NaN or infinite, for float arrays.
    pub fn first_non_finite(&self) -> Option<usize> {
        match self.dtype {
            DType::Float32 => le_chunks::<4>(&self.data).position(|b| !f32::from_le_bytes(b).is_finite()),
            DType::Float64 => le_chunks::<8>(&self.data).position(|b| !f64::from_le_bytes(b).is_finite()),
            _ => None,
        }
    }
}

fn le_chunks<const N: usize>(data: &[u8]) -> impl Iterator<Item = [u8; N]> + '_ {
    data.chunks_exact(N).map(|c| {
        let mut b = [0u8; N];
        b.copy_from_slice(c);
        b
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for d in DType::ALL {
            assert_eq!(DType::from_name(d.name()), Some(d));
        }
        assert_eq!(DType::from_name("float16"), None);
    }

    #[test]
    fn non_finite_is_found() {
        let mut data = Vec::new();
        for v in [1.0f64, 2.0, f64::NAN] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        let a = Array::new(DType::Float64, vec![3], data);
        assert_eq!(a.first_non_finite(), Some(2));
        assert_eq!(a.to_f32()[1], 2.0);
    }
}
