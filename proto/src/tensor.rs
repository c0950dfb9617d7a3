//! Dense tensors as raw little-endian bytes + dtype + shape, exactly as they travel.
//!
//! Conversions to and from Rust slices of the same element type are `memcpy`s (bytemuck), never
//! per-element loops; conversions between element types go through [`Tensor::to_f64`] and
//! [`Tensor::from_f64`].

use crate::dtype::DType;
use crate::error::{Error, Result};

// The wire format is little-endian and tensors reinterpret bytes in place; a big-endian host
// would need byte swaps on every conversion, which nothing here does.
#[cfg(not(target_endian = "little"))]
compile_error!("gymwire-proto assumes a little-endian host");

/// A Rust element type with a wire dtype.
pub trait Element: bytemuck::Pod {
    /// The dtype this type is stored as.
    const DTYPE: DType;
}

macro_rules! element {
    ($($t:ty => $d:ident),* $(,)?) => { $(impl Element for $t { const DTYPE: DType = DType::$d; })* };
}
element!(f64 => Float64, f32 => Float32, i64 => Int64, i32 => Int32, i16 => Int16, i8 => Int8,
         u64 => UInt64, u32 => UInt32, u16 => UInt16, u8 => UInt8);

/// A dense n-dimensional array.
///
/// # Shapes
/// `shape` is C-ordered, outermost first; `[]` is a scalar. `data.len() == numel * itemsize`
/// always holds (constructors check it).
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    dtype: DType,
    shape: Vec<usize>,
    data: Vec<u8>,
    /// A Python `bool`/`int`/`float` rather than a NumPy value (see [`Tensor::python_scalar`]).
    python_scalar: bool,
}

/// Product of a shape's dimensions (1 for a scalar), or None on overflow.
pub fn numel(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d))
}

fn shape_str(shape: &[usize]) -> String {
    match shape {
        [d] => format!("({d},)"),
        _ => format!("({})", shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    }
}

/// `(2, 3)`, NumPy's way of printing a shape.
pub fn format_shape(shape: &[usize]) -> String {
    shape_str(shape)
}

impl Tensor {
    /// A tensor from raw bytes; errors unless `data` holds exactly `numel(shape)` elements.
    pub fn from_bytes(dtype: DType, shape: Vec<usize>, data: Vec<u8>) -> Result<Tensor> {
        let n = numel(&shape)
            .and_then(|n| n.checked_mul(dtype.itemsize()))
            .ok_or_else(|| Error::InvalidArgument(format!("tensor shape {} overflows", shape_str(&shape))))?;
        if data.len() != n {
            return Err(Error::InvalidArgument(format!(
                "tensor of dtype {dtype} and shape {} needs {n} bytes, got {}",
                shape_str(&shape),
                data.len()
            )));
        }
        if dtype == DType::Bool && data.iter().any(|&b| b > 1) {
            return Err(Error::InvalidArgument("bool tensor has bytes other than 0 and 1".into()));
        }
        Ok(Tensor { dtype, shape, data, python_scalar: false })
    }

    /// A tensor holding a copy of `values` (one memcpy).
    pub fn from_slice<T: Element>(shape: Vec<usize>, values: &[T]) -> Result<Tensor> {
        Tensor::from_bytes(T::DTYPE, shape, bytemuck::cast_slice(values).to_vec())
    }

    /// A 0-d tensor.
    pub fn scalar<T: Element>(value: T) -> Tensor {
        Tensor { dtype: T::DTYPE, shape: Vec::new(), data: bytemuck::bytes_of(&value).to_vec(), python_scalar: false }
    }

    /// A bool tensor.
    pub fn from_bools(shape: Vec<usize>, values: &[bool]) -> Result<Tensor> {
        Tensor::from_bytes(DType::Bool, shape, values.iter().map(|&b| b as u8).collect())
    }

    /// A tensor of `dtype` whose elements are `values` cast like `numpy.asarray(values, dtype)`
    /// (floats to integers truncate toward zero, saturating; to float32 rounds to nearest).
    pub fn from_f64(dtype: DType, shape: Vec<usize>, values: &[f64]) -> Result<Tensor> {
        let n = numel(&shape).unwrap_or(usize::MAX);
        if n != values.len() {
            return Err(Error::InvalidArgument(format!(
                "{} values do not fill shape {}",
                values.len(),
                shape_str(&shape)
            )));
        }
        let mut data = vec![0u8; n * dtype.itemsize()];
        write_f64(dtype, values, &mut data);
        Ok(Tensor { dtype, shape, data, python_scalar: false })
    }

    /// Marks a 0-d bool, int64, uint64 or float64 tensor as a Python `bool`/`int`/`float`, so
    /// that a Python peer gives it back as one (the wire's `python_scalar`); errors for any
    /// other tensor.
    pub fn into_python_scalar(mut self) -> Result<Tensor> {
        if !self.shape.is_empty() || !matches!(self.dtype, DType::Bool | DType::Int64 | DType::UInt64 | DType::Float64)
        {
            return Err(Error::InvalidArgument(format!(
                "a Python scalar is a 0-d bool, int64, uint64 or float64 tensor, not {} of shape {}",
                self.dtype,
                shape_str(&self.shape)
            )));
        }
        self.python_scalar = true;
        Ok(self)
    }

    /// Whether this is a Python `bool`/`int`/`float` (info entries of Python envs), which a
    /// Python peer gives back as that type rather than as a NumPy scalar.
    pub fn python_scalar(&self) -> bool {
        self.python_scalar
    }

    /// Element type.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Shape, outermost first.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.data.len() / self.dtype.itemsize()
    }

    /// Raw little-endian bytes.
    pub fn bytes(&self) -> &[u8] {
        &self.data
    }

    /// The raw bytes, mutable (same length: dtype and shape stay). Bool tensors must keep
    /// bytes 0 and 1, which copying another bool tensor's bytes does.
    pub(crate) fn bytes_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }

    /// Consumes the tensor into its parts.
    pub fn into_parts(self) -> (DType, Vec<usize>, Vec<u8>) {
        (self.dtype, self.shape, self.data)
    }

    /// The elements as a `Vec<T>` (one memcpy); errors if `T` is not the dtype.
    pub fn to_vec<T: Element>(&self) -> Result<Vec<T>> {
        if T::DTYPE != self.dtype {
            return Err(Error::InvalidArgument(format!("tensor has dtype {}, expected {}", self.dtype, T::DTYPE)));
        }
        Ok(bytemuck::pod_collect_to_vec(&self.data))
    }

    /// The elements, borrowed, when the bytes happen to be aligned for `T`.
    pub fn as_slice<T: Element>(&self) -> Option<&[T]> {
        if T::DTYPE != self.dtype {
            return None;
        }
        bytemuck::try_cast_slice(&self.data).ok()
    }

    /// Every element converted to f64 (bool as 0/1).
    pub fn to_f64(&self) -> Vec<f64> {
        let mut out = vec![0.0; self.numel()];
        self.read_f64(&mut out);
        out
    }

    /// Writes every element, converted to f64, into `out` (`out.len() == numel`).
    pub fn read_f64(&self, out: &mut [f64]) {
        debug_assert_eq!(out.len(), self.numel());
        read_f64(self.dtype, &self.data, out);
    }

    /// Overwrites every element with `values` cast to the dtype, keeping the buffer: the
    /// allocation-free way to reuse one action tensor across the steps of a rollout.
    pub fn write_f64(&mut self, values: &[f64]) -> Result<()> {
        if values.len() != self.numel() {
            return Err(Error::InvalidArgument(format!(
                "{} values for a tensor of {} elements",
                values.len(),
                self.numel()
            )));
        }
        write_f64(self.dtype, values, &mut self.data);
        Ok(())
    }

    /// Element `i` as f64.
    pub fn get_f64(&self, i: usize) -> f64 {
        let s = self.dtype.itemsize();
        let mut one = [0.0];
        read_f64(self.dtype, &self.data[i * s..(i + 1) * s], &mut one);
        one[0]
    }
}

macro_rules! read_as {
    ($t:ty, $bytes:expr, $out:expr) => {{
        for (o, c) in $out.iter_mut().zip($bytes.chunks_exact(std::mem::size_of::<$t>())) {
            *o = <$t>::from_le_bytes(c.try_into().expect("chunk size")) as f64;
        }
    }};
}

macro_rules! write_as {
    ($t:ty, $values:expr, $bytes:expr) => {{
        for (c, &v) in $bytes.chunks_exact_mut(std::mem::size_of::<$t>()).zip($values) {
            c.copy_from_slice(&(v as $t).to_le_bytes());
        }
    }};
}

fn read_f64(dtype: DType, bytes: &[u8], out: &mut [f64]) {
    match dtype {
        DType::Float64 => read_as!(f64, bytes, out),
        DType::Float32 => read_as!(f32, bytes, out),
        DType::Float16 => {
            for (o, c) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                *o = f16_to_f64(u16::from_le_bytes([c[0], c[1]]));
            }
        }
        DType::Int64 => read_as!(i64, bytes, out),
        DType::Int32 => read_as!(i32, bytes, out),
        DType::Int16 => read_as!(i16, bytes, out),
        DType::Int8 => read_as!(i8, bytes, out),
        DType::UInt64 => read_as!(u64, bytes, out),
        DType::UInt32 => read_as!(u32, bytes, out),
        DType::UInt16 => read_as!(u16, bytes, out),
        DType::UInt8 | DType::Bool => read_as!(u8, bytes, out),
    }
}

fn write_f64(dtype: DType, values: &[f64], bytes: &mut [u8]) {
    match dtype {
        DType::Float64 => bytes.copy_from_slice(bytemuck::cast_slice(values)),
        DType::Float32 => write_as!(f32, values, bytes),
        DType::Float16 => {
            for (c, &v) in bytes.chunks_exact_mut(2).zip(values) {
                c.copy_from_slice(&f64_to_f16(v).to_le_bytes());
            }
        }
        DType::Int64 => write_as!(i64, values, bytes),
        DType::Int32 => write_as!(i32, values, bytes),
        DType::Int16 => write_as!(i16, values, bytes),
        DType::Int8 => write_as!(i8, values, bytes),
        DType::UInt64 => write_as!(u64, values, bytes),
        DType::UInt32 => write_as!(u32, values, bytes),
        DType::UInt16 => write_as!(u16, values, bytes),
        DType::UInt8 => write_as!(u8, values, bytes),
        DType::Bool => {
            for (b, &v) in bytes.iter_mut().zip(values) {
                *b = (v != 0.0) as u8;
            }
        }
    }
}

/// IEEE binary16 bits to f64 (exact).
pub fn f16_to_f64(h: u16) -> f64 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = ((h >> 10) & 0x1f) as i32;
    let frac = (h & 0x3ff) as f64;
    match exp {
        0 => sign * frac * 2f64.powi(-24),
        31 if frac == 0.0 => sign * f64::INFINITY,
        31 => f64::NAN,
        e => sign * (1.0 + frac / 1024.0) * 2f64.powi(e - 15),
    }
}

/// f64 to IEEE binary16 bits, rounding to nearest even (NumPy's `astype(float16)`).
pub fn f64_to_f16(v: f64) -> u16 {
    if v.is_nan() {
        return 0x7e00;
    }
    let sign: u16 = if v.is_sign_negative() { 0x8000 } else { 0 };
    let a = v.abs();
    if a >= 65520.0 {
        return sign | 0x7c00; // rounds to infinity
    }
    if a < 2f64.powi(-14) {
        // Subnormal: units of 2^-24, round half to even.
        let q = a / 2f64.powi(-24);
        return sign | round_half_even(q) as u16;
    }
    let e = a.log2().floor() as i32;
    let (e, m) = {
        let m = a / 2f64.powi(e) - 1.0; // in [0, 1)
        let q = round_half_even(m * 1024.0);
        if q >= 1024.0 { (e + 1, 0.0) } else { (e, q) }
    };
    if e > 15 {
        return sign | 0x7c00;
    }
    sign | (((e + 15) as u16) << 10) | m as u16
}

fn round_half_even(q: f64) -> f64 {
    let r = q.round();
    if (q - q.trunc() - 0.5).abs() < f64::EPSILON && r % 2.0 != 0.0 { r - 1.0 } else { r }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_roundtrip_and_length_check() {
        let t = Tensor::from_slice(vec![2, 2], &[1.0f64, 2.0, 3.0, 4.0]).unwrap();
        assert_eq!(t.bytes().len(), 32);
        assert_eq!(t.to_vec::<f64>().unwrap(), vec![1.0, 2.0, 3.0, 4.0]);
        assert!(t.to_vec::<f32>().is_err());
        let err = Tensor::from_bytes(DType::Float32, vec![3], vec![0; 8]).unwrap_err();
        assert!(err.to_string().contains("needs 12 bytes, got 8"), "{err}");
        assert!(Tensor::from_bytes(DType::Bool, vec![1], vec![2]).is_err());
    }

    #[test]
    fn casts_follow_numpy() {
        let t = Tensor::from_f64(DType::Int32, vec![3], &[1.9, -1.9, 0.0]).unwrap();
        assert_eq!(t.to_vec::<i32>().unwrap(), vec![1, -1, 0]);
        let t = Tensor::from_f64(DType::Float32, vec![1], &[0.1]).unwrap();
        assert_eq!(t.to_vec::<f32>().unwrap(), vec![0.1f32]);
        assert_eq!(t.to_f64(), vec![0.1f32 as f64]);
    }

    #[test]
    fn f16_roundtrip_exact_values() {
        for &v in &[0.0, 1.0, -2.5, 65504.0, 6.103515625e-05, 5.960464477539063e-08, 0.333251953125] {
            assert_eq!(f16_to_f64(f64_to_f16(v)), v, "{v}");
        }
        assert_eq!(f64_to_f16(1e6), 0x7c00);
        assert!(f16_to_f64(f64_to_f16(f64::NAN)).is_nan());
        // 1 + 2^-11 is halfway between 1 and the next float16: ties to even (1.0).
        assert_eq!(f16_to_f64(f64_to_f16(1.0 + 2f64.powi(-11))), 1.0);
    }
}
