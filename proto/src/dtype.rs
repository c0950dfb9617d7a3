//! Element types, named after NumPy's dtypes.

use crate::error::{Error, Result};
use crate::pb;

/// The element type of a tensor or Box space.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    /// numpy.bool_, stored as one byte 0/1.
    Bool,
    /// numpy.int8
    Int8,
    /// numpy.int16
    Int16,
    /// numpy.int32
    Int32,
    /// numpy.int64
    Int64,
    /// numpy.uint8
    UInt8,
    /// numpy.uint16
    UInt16,
    /// numpy.uint32
    UInt32,
    /// numpy.uint64
    UInt64,
    /// numpy.float16 (IEEE binary16)
    Float16,
    /// numpy.float32
    Float32,
    /// numpy.float64
    Float64,
}

impl DType {
    /// Bytes per element.
    pub const fn itemsize(self) -> usize {
        match self {
            DType::Bool | DType::Int8 | DType::UInt8 => 1,
            DType::Int16 | DType::UInt16 | DType::Float16 => 2,
            DType::Int32 | DType::UInt32 | DType::Float32 => 4,
            DType::Int64 | DType::UInt64 | DType::Float64 => 8,
        }
    }

    /// NumPy's name for it.
    pub const fn name(self) -> &'static str {
        match self {
            DType::Bool => "bool",
            DType::Int8 => "int8",
            DType::Int16 => "int16",
            DType::Int32 => "int32",
            DType::Int64 => "int64",
            DType::UInt8 => "uint8",
            DType::UInt16 => "uint16",
            DType::UInt32 => "uint32",
            DType::UInt64 => "uint64",
            DType::Float16 => "float16",
            DType::Float32 => "float32",
            DType::Float64 => "float64",
        }
    }

    /// True for float16/32/64.
    pub const fn is_float(self) -> bool {
        matches!(self, DType::Float16 | DType::Float32 | DType::Float64)
    }

    /// True for the signed and unsigned integer types (not bool).
    pub const fn is_integer(self) -> bool {
        !self.is_float() && !matches!(self, DType::Bool)
    }

    /// `numpy.can_cast(self, to)` under the "safe" rule, which `Box.contains` uses: a float64
    /// value is not in a float32 Box, a float32 value is in a float64 one.
    pub fn can_cast_safely(self, to: DType) -> bool {
        use DType::*;
        if self == to {
            return true;
        }
        match (self, to) {
            (Bool, _) => true,
            (_, Bool) => false,
            (Float16, Float32 | Float64) | (Float32, Float64) => true,
            (f, _) if f.is_float() => false,
            // Integers into floats: exact when the float's mantissa is wide enough.
            (i, Float16) => matches!(i, Int8 | UInt8),
            (i, Float32) => matches!(i, Int8 | UInt8 | Int16 | UInt16),
            (i, Float64) => matches!(i, Int8 | UInt8 | Int16 | UInt16 | Int32 | UInt32),
            (a, b) => {
                let (sa, sb) = (a.is_signed(), b.is_signed());
                match (sa, sb) {
                    (true, true) | (false, false) => a.itemsize() <= b.itemsize(),
                    (false, true) => a.itemsize() < b.itemsize(),
                    (true, false) => false,
                }
            }
        }
    }

    fn is_signed(self) -> bool {
        matches!(self, DType::Int8 | DType::Int16 | DType::Int32 | DType::Int64)
    }

    /// The wire enum.
    pub fn to_pb(self) -> pb::DType {
        match self {
            DType::Bool => pb::DType::DtypeBool,
            DType::Int8 => pb::DType::DtypeInt8,
            DType::Int16 => pb::DType::DtypeInt16,
            DType::Int32 => pb::DType::DtypeInt32,
            DType::Int64 => pb::DType::DtypeInt64,
            DType::UInt8 => pb::DType::DtypeUint8,
            DType::UInt16 => pb::DType::DtypeUint16,
            DType::UInt32 => pb::DType::DtypeUint32,
            DType::UInt64 => pb::DType::DtypeUint64,
            DType::Float16 => pb::DType::DtypeFloat16,
            DType::Float32 => pb::DType::DtypeFloat32,
            DType::Float64 => pb::DType::DtypeFloat64,
        }
    }

    /// From the wire enum's number; unspecified or unknown numbers are an error.
    pub fn from_pb(n: i32) -> Result<DType> {
        let d = match pb::DType::try_from(n) {
            Ok(pb::DType::DtypeBool) => DType::Bool,
            Ok(pb::DType::DtypeInt8) => DType::Int8,
            Ok(pb::DType::DtypeInt16) => DType::Int16,
            Ok(pb::DType::DtypeInt32) => DType::Int32,
            Ok(pb::DType::DtypeInt64) => DType::Int64,
            Ok(pb::DType::DtypeUint8) => DType::UInt8,
            Ok(pb::DType::DtypeUint16) => DType::UInt16,
            Ok(pb::DType::DtypeUint32) => DType::UInt32,
            Ok(pb::DType::DtypeUint64) => DType::UInt64,
            Ok(pb::DType::DtypeFloat16) => DType::Float16,
            Ok(pb::DType::DtypeFloat32) => DType::Float32,
            Ok(pb::DType::DtypeFloat64) => DType::Float64,
            Ok(pb::DType::DtypeUnspecified) | Err(_) => {
                return Err(Error::InvalidArgument(format!(
                    "dtype {n} is not a valid DType; expected one of bool, int8..int64, \
                     uint8..uint64, float16, float32, float64"
                )));
            }
        };
        Ok(d)
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
