//! dm_env_rpc tensors ⟷ gymwire tensors, and the element-type mapping between them.
//!
//! dm_env_rpc has no int16, uint16 or float16: those gymwire dtypes travel widened (int32,
//! uint32, float) and come back narrowed, with a range check for the integers (float16 rounds
//! to nearest, as `numpy.astype` does). Every other dtype maps one to one.

use gymwire_proto::foreign::dm_env_rpc::v1 as dm;
use gymwire_proto::tensor::numel;
use gymwire_proto::{DType, Error, Result, Tensor};

use dm::tensor::Payload;

/// The dm_env_rpc element type a gymwire dtype travels as.
pub(crate) fn dm_dtype(d: DType) -> dm::DataType {
    match d {
        DType::Bool => dm::DataType::Bool,
        DType::Int8 => dm::DataType::Int8,
        DType::Int16 | DType::Int32 => dm::DataType::Int32,
        DType::Int64 => dm::DataType::Int64,
        DType::UInt8 => dm::DataType::Uint8,
        DType::UInt16 | DType::UInt32 => dm::DataType::Uint32,
        DType::UInt64 => dm::DataType::Uint64,
        DType::Float16 | DType::Float32 => dm::DataType::Float,
        DType::Float64 => dm::DataType::Double,
    }
}

/// The gymwire dtype of a numeric dm_env_rpc type (for specs of servers that are not gymwire).
pub(crate) fn gym_dtype(d: dm::DataType) -> Option<DType> {
    Some(match d {
        dm::DataType::Bool => DType::Bool,
        dm::DataType::Int8 => DType::Int8,
        dm::DataType::Int32 => DType::Int32,
        dm::DataType::Int64 => DType::Int64,
        dm::DataType::Uint8 => DType::UInt8,
        dm::DataType::Uint32 => DType::UInt32,
        dm::DataType::Uint64 => DType::UInt64,
        dm::DataType::Float => DType::Float32,
        dm::DataType::Double => DType::Float64,
        dm::DataType::InvalidDataType | dm::DataType::String | dm::DataType::Proto => return None,
    })
}

/// dm_env_rpc's name of the payload field for a type, as its error messages and Python's
/// `tensor_utils` spell it.
pub(crate) fn payload_name(p: &Payload) -> &'static str {
    match p {
        Payload::Floats(_) => "floats",
        Payload::Doubles(_) => "doubles",
        Payload::Int8s(_) => "int8s",
        Payload::Int32s(_) => "int32s",
        Payload::Int64s(_) => "int64s",
        Payload::Uint8s(_) => "uint8s",
        Payload::Uint32s(_) => "uint32s",
        Payload::Uint64s(_) => "uint64s",
        Payload::Bools(_) => "bools",
        Payload::Strings(_) => "strings",
        Payload::Protos(_) => "protos",
    }
}

/// The element type a payload holds.
pub(crate) fn payload_dtype(p: &Payload) -> dm::DataType {
    match p {
        Payload::Floats(_) => dm::DataType::Float,
        Payload::Doubles(_) => dm::DataType::Double,
        Payload::Int8s(_) => dm::DataType::Int8,
        Payload::Int32s(_) => dm::DataType::Int32,
        Payload::Int64s(_) => dm::DataType::Int64,
        Payload::Uint8s(_) => dm::DataType::Uint8,
        Payload::Uint32s(_) => dm::DataType::Uint32,
        Payload::Uint64s(_) => dm::DataType::Uint64,
        Payload::Bools(_) => dm::DataType::Bool,
        Payload::Strings(_) => dm::DataType::String,
        Payload::Protos(_) => dm::DataType::Proto,
    }
}

fn payload_len(p: &Payload) -> usize {
    match p {
        Payload::Floats(a) => a.array.len(),
        Payload::Doubles(a) => a.array.len(),
        Payload::Int8s(a) => a.array.len(),
        Payload::Int32s(a) => a.array.len(),
        Payload::Int64s(a) => a.array.len(),
        Payload::Uint8s(a) => a.array.len(),
        Payload::Uint32s(a) => a.array.len(),
        Payload::Uint64s(a) => a.array.len(),
        Payload::Bools(a) => a.array.len(),
        Payload::Strings(a) => a.array.len(),
        Payload::Protos(a) => a.array.len(),
    }
}

/// A gymwire tensor as a dm_env_rpc tensor (observations; the widening dtypes widen).
pub(crate) fn to_dm(t: &Tensor) -> dm::Tensor {
    let shape = t.shape().iter().map(|&d| d as i32).collect();
    let bytes = t.bytes();
    let payload = match t.dtype() {
        DType::Float32 => Payload::Floats(dm::tensor::FloatArray { array: bytemuck::pod_collect_to_vec(bytes) }),
        DType::Float16 => {
            Payload::Floats(dm::tensor::FloatArray { array: t.to_f64().into_iter().map(|v| v as f32).collect() })
        }
        DType::Float64 => Payload::Doubles(dm::tensor::DoubleArray { array: bytemuck::pod_collect_to_vec(bytes) }),
        DType::Int8 => Payload::Int8s(dm::tensor::Int8Array { array: bytes.to_vec() }),
        DType::UInt8 => Payload::Uint8s(dm::tensor::Uint8Array { array: bytes.to_vec() }),
        DType::Int16 => Payload::Int32s(dm::tensor::Int32Array {
            array: bytemuck::pod_collect_to_vec::<u8, i16>(bytes).into_iter().map(i32::from).collect(),
        }),
        DType::Int32 => Payload::Int32s(dm::tensor::Int32Array { array: bytemuck::pod_collect_to_vec(bytes) }),
        DType::Int64 => Payload::Int64s(dm::tensor::Int64Array { array: bytemuck::pod_collect_to_vec(bytes) }),
        DType::UInt16 => Payload::Uint32s(dm::tensor::Uint32Array {
            array: bytemuck::pod_collect_to_vec::<u8, u16>(bytes).into_iter().map(u32::from).collect(),
        }),
        DType::UInt32 => Payload::Uint32s(dm::tensor::Uint32Array { array: bytemuck::pod_collect_to_vec(bytes) }),
        DType::UInt64 => Payload::Uint64s(dm::tensor::Uint64Array { array: bytemuck::pod_collect_to_vec(bytes) }),
        DType::Bool => Payload::Bools(dm::tensor::BoolArray { array: bytes.iter().map(|&b| b != 0).collect() }),
    };
    dm::Tensor { payload: Some(payload), shape }
}

/// A string as a 0-d dm_env_rpc tensor (Text observations).
pub(crate) fn text_to_dm(s: &str) -> dm::Tensor {
    dm::Tensor {
        payload: Some(Payload::Strings(dm::tensor::StringArray { array: vec![s.to_string()] })),
        shape: vec![],
    }
}

/// The shape a dm_env_rpc tensor of `len` payload elements stands for, against the `want`ed
/// shape (the spec's; `None` accepts any): at most one -1 (inferred from `len`), and `len` is
/// the shape's size or 1 (a broadcast scalar). Errors name `what`.
pub(crate) fn resolve_shape(given: &[i32], len: usize, want: Option<&[usize]>, what: &str) -> Result<Vec<usize>> {
    let variable = given.iter().filter(|&&d| d < 0).count();
    if variable > 1 || given.iter().any(|&d| d < -1) {
        return Err(Error::InvalidArgument(format!(
            "{what}: shape {given:?} has more than one variable (-1) dimension; at most one may be inferred"
        )));
    }
    let known: usize = given.iter().filter(|&&d| d >= 0).map(|&d| d as usize).product();
    let shape: Vec<usize> = if variable == 1 {
        if known == 0 || !len.is_multiple_of(known) {
            return Err(Error::InvalidArgument(format!(
                "{what}: {len} elements do not fill shape {given:?} for any value of its -1 dimension"
            )));
        }
        given.iter().map(|&d| if d < 0 { len / known } else { d as usize }).collect()
    } else if given.is_empty() && want.is_none_or(|w| !w.is_empty()) && len != 1 {
        // An unshaped payload is a vector, as dm_env_rpc's `pack_tensor` of a list produces.
        vec![len]
    } else {
        given.iter().map(|&d| d as usize).collect()
    };
    if let Some(w) = want
        && shape != w
    {
        return Err(Error::InvalidArgument(format!("{what}: shape {shape:?}, expected {w:?}")));
    }
    let n = numel(&shape).ok_or_else(|| Error::InvalidArgument(format!("{what}: shape {shape:?} overflows")))?;
    if len != n && len != 1 {
        return Err(Error::InvalidArgument(format!(
            "{what}: {len} elements for shape {shape:?} ({n} elements); send {n}, or one to broadcast"
        )));
    }
    Ok(shape)
}

/// `n` copies of `v` when `v` is one element (dm_env_rpc's broadcast), else `v`.
fn broadcast<T: Clone>(v: Vec<T>, n: usize) -> Vec<T> {
    if v.len() == 1 && n != 1 { vec![v[0].clone(); n] } else { v }
}

fn narrow<S: Copy + std::fmt::Display, T: TryFrom<S> + bytemuck::Pod>(
    v: Vec<S>,
    what: &str,
    to: DType,
) -> Result<Vec<u8>> {
    let out = v
        .into_iter()
        .map(|x| T::try_from(x).map_err(|_| Error::InvalidAction(format!("{what}: {x} does not fit in {to}"))))
        .collect::<Result<Vec<T>>>()?;
    Ok(bytemuck::cast_slice(&out).to_vec())
}

/// A dm_env_rpc tensor as a gymwire tensor of dtype `want` and shape `shape` (an action). The
/// payload must be exactly the type `want` travels as ([`dm_dtype`]): dm_env_rpc servers refuse
/// other types rather than cast them.
pub(crate) fn from_dm(t: dm::Tensor, want: DType, shape: &[usize], what: &str) -> Result<Tensor> {
    let payload = t.payload.ok_or_else(|| Error::InvalidArgument(format!("{what}: the tensor has no payload")))?;
    let expected = dm_dtype(want);
    if payload_dtype(&payload) != expected {
        return Err(Error::InvalidAction(format!(
            "{what}: a {} payload, expected {} ({} travels as dm_env_rpc {})",
            payload_name(&payload),
            expected.as_str_name(),
            want,
            expected.as_str_name()
        )));
    }
    let shape = resolve_shape(&t.shape, payload_len(&payload), Some(shape), what)?;
    let n = numel(&shape).unwrap_or(0);
    let bytes: Vec<u8> = match (payload, want) {
        (Payload::Floats(a), DType::Float16) => {
            return Tensor::from_f64(
                DType::Float16,
                shape,
                &broadcast(a.array, n).into_iter().map(f64::from).collect::<Vec<_>>(),
            );
        }
        (Payload::Floats(a), _) => bytemuck::cast_slice(&broadcast(a.array, n)).to_vec(),
        (Payload::Doubles(a), _) => bytemuck::cast_slice(&broadcast(a.array, n)).to_vec(),
        (Payload::Int8s(a), _) => broadcast(a.array, n),
        (Payload::Uint8s(a), _) => broadcast(a.array, n),
        (Payload::Int32s(a), DType::Int16) => narrow::<i32, i16>(broadcast(a.array, n), what, want)?,
        (Payload::Int32s(a), _) => bytemuck::cast_slice(&broadcast(a.array, n)).to_vec(),
        (Payload::Int64s(a), _) => bytemuck::cast_slice(&broadcast(a.array, n)).to_vec(),
        (Payload::Uint32s(a), DType::UInt16) => narrow::<u32, u16>(broadcast(a.array, n), what, want)?,
        (Payload::Uint32s(a), _) => bytemuck::cast_slice(&broadcast(a.array, n)).to_vec(),
        (Payload::Uint64s(a), _) => bytemuck::cast_slice(&broadcast(a.array, n)).to_vec(),
        (Payload::Bools(a), _) => broadcast(a.array, n).into_iter().map(u8::from).collect(),
        (p @ (Payload::Strings(_) | Payload::Protos(_)), _) => {
            return Err(Error::InvalidAction(format!("{what}: a {} payload is not numeric", payload_name(&p))));
        }
    };
    Tensor::from_bytes(want, shape, bytes)
}

/// A dm_env_rpc tensor as a gymwire tensor of the dtype its payload holds (observations of a
/// server that is not gymwire). `Ok(Err(s))` for a 0-d string tensor.
pub(crate) fn from_dm_any(t: dm::Tensor, what: &str) -> Result<std::result::Result<Tensor, String>> {
    let payload = t.payload.ok_or_else(|| Error::InvalidArgument(format!("{what}: the tensor has no payload")))?;
    if let Payload::Strings(mut s) = payload {
        if s.array.len() == 1 && t.shape.iter().all(|&d| d == 1) {
            return Ok(Err(s.array.remove(0)));
        }
        return Err(Error::Unsupported(format!("{what}: string tensors other than scalars are not supported")));
    }
    let dtype = gym_dtype(payload_dtype(&payload))
        .ok_or_else(|| Error::Unsupported(format!("{what}: {} payloads are not supported", payload_name(&payload))))?;
    let shape = resolve_shape(&t.shape, payload_len(&payload), None, what)?;
    let tensor = from_dm(
        dm::Tensor { payload: Some(payload), shape: shape.iter().map(|&d| d as i32).collect() },
        dtype,
        &shape,
        what,
    )?;
    Ok(Ok(tensor))
}

/// The string of a 0-d string tensor (a Text action or a setting).
pub(crate) fn text_from_dm(t: dm::Tensor, what: &str) -> Result<String> {
    match t.payload {
        Some(Payload::Strings(mut s)) if s.array.len() == 1 && t.shape.iter().all(|&d| d == 1) => Ok(s.array.remove(0)),
        Some(p) => Err(Error::InvalidArgument(format!("{what}: a {} tensor, expected one string", payload_name(&p)))),
        None => Err(Error::InvalidArgument(format!("{what}: the tensor has no payload"))),
    }
}

/// The integer of a one-element integer tensor (a seed setting).
pub(crate) fn int_from_dm(t: &dm::Tensor, what: &str) -> Result<i128> {
    let v: Option<i128> = match &t.payload {
        Some(Payload::Int8s(a)) if a.array.len() == 1 => Some(i128::from(a.array[0] as i8)),
        Some(Payload::Uint8s(a)) if a.array.len() == 1 => Some(i128::from(a.array[0])),
        Some(Payload::Int32s(a)) if a.array.len() == 1 => Some(i128::from(a.array[0])),
        Some(Payload::Int64s(a)) if a.array.len() == 1 => Some(i128::from(a.array[0])),
        Some(Payload::Uint32s(a)) if a.array.len() == 1 => Some(i128::from(a.array[0])),
        Some(Payload::Uint64s(a)) if a.array.len() == 1 => Some(i128::from(a.array[0])),
        _ => None,
    };
    v.ok_or_else(|| {
        Error::InvalidArgument(format!(
            "{what}: expected one integer, got {}",
            t.payload.as_ref().map_or("an empty tensor".to_string(), |p| format!(
                "{} of {}",
                payload_name(p),
                payload_len(p)
            ))
        ))
    })
}

/// Bounds of a spec: one value for every element, or one per element.
pub(crate) enum Bound {
    Float(Vec<f64>),
    Int(Vec<i64>),
}

/// A `TensorSpec.Value` of type `dtype` holding `b` (one value when all are equal).
pub(crate) fn bound_to_dm(dtype: dm::DataType, b: Bound) -> Option<dm::tensor_spec::Value> {
    use dm::tensor_spec::value::Payload as V;
    let uniform = |v: &[f64]| v.windows(2).all(|w| w[0] == w[1]);
    let vals: Vec<f64> = match b {
        Bound::Float(v) => v,
        Bound::Int(v) => {
            // Integer bounds convert exactly for every type but (u)int64 beyond 2^53, which only
            // those two payloads carry; keep them as integers there.
            let one = v.windows(2).all(|w| w[0] == w[1]);
            let v = if one && !v.is_empty() { vec![v[0]] } else { v };
            return Some(dm::tensor_spec::Value {
                payload: Some(match dtype {
                    dm::DataType::Int64 => V::Int64s(dm::tensor::Int64Array { array: v }),
                    dm::DataType::Uint64 => {
                        V::Uint64s(dm::tensor::Uint64Array { array: v.into_iter().map(|x| x.max(0) as u64).collect() })
                    }
                    _ => return bound_to_dm(dtype, Bound::Float(v.into_iter().map(|x| x as f64).collect())),
                }),
            });
        }
    };
    let vals = if uniform(&vals) && !vals.is_empty() { vec![vals[0]] } else { vals };
    let payload = match dtype {
        dm::DataType::Float => V::Floats(dm::tensor::FloatArray { array: vals.iter().map(|&x| x as f32).collect() }),
        dm::DataType::Double => V::Doubles(dm::tensor::DoubleArray { array: vals }),
        dm::DataType::Int8 => V::Int8s(dm::tensor::Int8Array { array: vals.iter().map(|&x| x as i8 as u8).collect() }),
        dm::DataType::Int32 => V::Int32s(dm::tensor::Int32Array { array: vals.iter().map(|&x| x as i32).collect() }),
        dm::DataType::Int64 => V::Int64s(dm::tensor::Int64Array { array: vals.iter().map(|&x| x as i64).collect() }),
        dm::DataType::Uint8 => V::Uint8s(dm::tensor::Uint8Array { array: vals.iter().map(|&x| x as u8).collect() }),
        dm::DataType::Uint32 => V::Uint32s(dm::tensor::Uint32Array { array: vals.iter().map(|&x| x as u32).collect() }),
        dm::DataType::Uint64 => V::Uint64s(dm::tensor::Uint64Array { array: vals.iter().map(|&x| x as u64).collect() }),
        _ => return None,
    };
    Some(dm::tensor_spec::Value { payload: Some(payload) })
}

/// The bound values of a `TensorSpec.Value` as floats, `n` of them (a scalar bound repeats).
pub(crate) fn bound_from_dm(v: &dm::tensor_spec::Value, n: usize) -> Option<Vec<f64>> {
    use dm::tensor_spec::value::Payload as V;
    let vals: Vec<f64> = match v.payload.as_ref()? {
        V::Floats(a) => a.array.iter().map(|&x| f64::from(x)).collect(),
        V::Doubles(a) => a.array.clone(),
        V::Int8s(a) => a.array.iter().map(|&x| f64::from(x as i8)).collect(),
        V::Int32s(a) => a.array.iter().map(|&x| f64::from(x)).collect(),
        V::Int64s(a) => a.array.iter().map(|&x| x as f64).collect(),
        V::Uint8s(a) => a.array.iter().map(|&x| f64::from(x)).collect(),
        V::Uint32s(a) => a.array.iter().map(|&x| f64::from(x)).collect(),
        V::Uint64s(a) => a.array.iter().map(|&x| x as f64).collect(),
    };
    match vals.len() {
        1 => Some(vec![vals[0]; n]),
        k if k == n => Some(vals),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_dtype_round_trips_and_the_narrow_ones_travel_widened() {
        for dtype in [
            DType::Bool,
            DType::Int8,
            DType::Int16,
            DType::Int32,
            DType::Int64,
            DType::UInt8,
            DType::UInt16,
            DType::UInt32,
            DType::UInt64,
            DType::Float16,
            DType::Float32,
            DType::Float64,
        ] {
            let t = Tensor::from_f64(dtype, vec![2, 2], &[0.0, 1.0, 1.0, 0.0]).unwrap();
            let d = to_dm(&t);
            assert_eq!(payload_dtype(d.payload.as_ref().unwrap()), dm_dtype(dtype), "{dtype}");
            assert_eq!(d.shape, vec![2, 2]);
            assert_eq!(from_dm(d, dtype, &[2, 2], "x").unwrap(), t, "{dtype}");
        }
    }

    #[test]
    fn a_single_element_broadcasts_and_one_dimension_may_be_inferred() {
        let one =
            dm::Tensor { payload: Some(Payload::Floats(dm::tensor::FloatArray { array: vec![0.5] })), shape: vec![3] };
        let t = from_dm(one, DType::Float32, &[3], "a").unwrap();
        assert_eq!(t.to_vec::<f32>().unwrap(), vec![0.5; 3]);
        let inferred = dm::Tensor {
            payload: Some(Payload::Int64s(dm::tensor::Int64Array { array: vec![1, 2, 3, 4] })),
            shape: vec![-1, 2],
        };
        assert_eq!(from_dm(inferred, DType::Int64, &[2, 2], "a").unwrap().shape(), &[2, 2]);
        let two = dm::Tensor {
            payload: Some(Payload::Int64s(dm::tensor::Int64Array { array: vec![1, 2, 3, 4] })),
            shape: vec![-1, -1],
        };
        let e = from_dm(two, DType::Int64, &[2, 2], "action").unwrap_err().to_string();
        assert!(e.contains("more than one variable"), "{e}");
    }

    #[test]
    fn wrong_types_shapes_and_ranges_are_refused_with_what_was_expected() {
        let doubles = dm::Tensor {
            payload: Some(Payload::Doubles(dm::tensor::DoubleArray { array: vec![0.0; 2] })),
            shape: vec![2],
        };
        let e = from_dm(doubles, DType::Float32, &[2], "action uid 1").unwrap_err().to_string();
        assert!(e.contains("doubles payload, expected FLOAT"), "{e}");
        let extra_dim = dm::Tensor {
            payload: Some(Payload::Floats(dm::tensor::FloatArray { array: vec![0.0; 2] })),
            shape: vec![2, 1],
        };
        let e = from_dm(extra_dim, DType::Float32, &[2], "a").unwrap_err().to_string();
        assert!(e.contains("shape [2, 1], expected [2]"), "{e}");
        let short = dm::Tensor {
            payload: Some(Payload::Floats(dm::tensor::FloatArray { array: vec![0.0; 2] })),
            shape: vec![3],
        };
        assert!(from_dm(short, DType::Float32, &[3], "a").is_err());
        let big = dm::Tensor {
            payload: Some(Payload::Int32s(dm::tensor::Int32Array { array: vec![70_000] })),
            shape: vec![],
        };
        let e = from_dm(big, DType::Int16, &[], "a").unwrap_err().to_string();
        assert!(e.contains("70000 does not fit in int16"), "{e}");
    }

    #[test]
    fn bounds_collapse_to_one_value_when_uniform_and_keep_their_type() {
        use dm::tensor_spec::value::Payload as V;
        let b = bound_to_dm(dm::DataType::Float, Bound::Float(vec![-2.0, -2.0])).unwrap();
        assert!(matches!(b.payload, Some(V::Floats(ref a)) if a.array == vec![-2.0]));
        assert_eq!(bound_from_dm(&b, 2).unwrap(), vec![-2.0, -2.0]);
        let b = bound_to_dm(dm::DataType::Int64, Bound::Int(vec![0, 1, 2])).unwrap();
        assert!(matches!(b.payload, Some(V::Int64s(ref a)) if a.array == vec![0, 1, 2]));
        assert!(bound_from_dm(&b, 2).is_none());
    }
}
