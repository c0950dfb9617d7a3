//! Python objects ⟷ the core's values and spaces.
//!
//! NumPy arrays are read through rust-numpy (one memcpy out of a contiguous array) and made
//! with it (one memcpy in), never element by element in Python. The rules are the wire's:
//! arrays and NumPy scalars keep their dtype; Python `bool`/`int`/`float` are 0-d
//! bool/int64/float64; `str` is text; mappings are dicts (in order, `None` entries left out:
//! the schema has no null); lists and tuples are tuples; anything else travels as its `repr`.

use numpy::prelude::*;
use numpy::{PyArray, PyArrayDescr, PyArrayDyn, PyUntypedArray};
use pyo3::intern;
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyMapping, PyString, PyTuple};

use gymwire_proto::space::{BoxSpace, MultiDiscreteSpace};
use gymwire_proto::{DType, Dict, Error, Result, Space, Tensor, Value};

/// The core dtype of a NumPy dtype; `None` for one the wire does not carry (complex, object,
/// strings, datetimes).
fn dtype_of(descr: &Bound<'_, PyArrayDescr>) -> Option<DType> {
    Some(match (descr.kind(), descr.itemsize()) {
        (b'b', 1) => DType::Bool,
        (b'i', 1) => DType::Int8,
        (b'i', 2) => DType::Int16,
        (b'i', 4) => DType::Int32,
        (b'i', 8) => DType::Int64,
        (b'u', 1) => DType::UInt8,
        (b'u', 2) => DType::UInt16,
        (b'u', 4) => DType::UInt32,
        (b'u', 8) => DType::UInt64,
        (b'f', 2) => DType::Float16,
        (b'f', 4) => DType::Float32,
        (b'f', 8) => DType::Float64,
        _ => return None,
    })
}

fn py_error(e: PyErr) -> Error {
    Error::InvalidArgument(e.to_string())
}

/// An error's text without its variant's prefix, for nesting into another message.
pub(crate) fn detail(e: &Error) -> String {
    match e {
        Error::InvalidArgument(s) | Error::InvalidAction(s) | Error::Env(s) | Error::Unsupported(s) => s.clone(),
        other => other.message(),
    }
}

/// Copies a typed array's elements (C order whatever its layout).
fn elements<T: numpy::Element + gymwire_proto::tensor::Element>(
    a: &Bound<'_, PyUntypedArray>,
    dtype: DType,
) -> Result<Tensor> {
    let typed = a.cast::<PyArrayDyn<T>>().map_err(|e| Error::InvalidArgument(e.to_string()))?;
    let shape = a.shape().to_vec();
    let mut t = match typed.readonly().as_slice() {
        Ok(s) => Tensor::from_slice(shape, s)?,
        Err(_) => {
            // Not C-contiguous (a flipped render, a transposed or strided view): numpy copies it
            // in C order first.
            let py = a.py();
            let c = py.import("numpy").and_then(|np| np.call_method1("ascontiguousarray", (a,))).map_err(py_error)?;
            let c = c.cast::<PyArrayDyn<T>>().map_err(|e| Error::InvalidArgument(e.to_string()))?;
            let ro = c.readonly();
            Tensor::from_slice(shape, ro.as_slice().map_err(|e| Error::InvalidArgument(e.to_string()))?)?
        }
    };
    debug_assert_eq!(t.dtype(), dtype);
    if t.dtype() != dtype {
        t = Tensor::from_bytes(dtype, t.shape().to_vec(), t.bytes().to_vec())?;
    }
    Ok(t)
}

/// An ndarray as a tensor of its exact dtype.
pub(crate) fn array_to_tensor(a: &Bound<'_, PyUntypedArray>) -> Result<Tensor> {
    let py = a.py();
    let descr = a.dtype();
    let Some(dtype) = dtype_of(&descr) else {
        return Err(Error::InvalidArgument(format!(
            "dtype {} cannot travel on the wire; expected bool, (u)int8..64 or float16/32/64",
            descr.str().map(|s| s.to_string()).unwrap_or_default()
        )));
    };
    if descr.is_native_byteorder() == Some(false) {
        // A big-endian array: numpy swaps it into native order, then the usual path.
        let native = a
            .call_method1(intern!(py, "astype"), (dtype.name(),))
            .and_then(|x| x.cast_into::<PyUntypedArray>().map_err(PyErr::from))
            .map_err(py_error)?;
        return array_to_tensor(&native);
    }
    match dtype {
        DType::Bool => {
            let bytes = a
                .call_method1(intern!(py, "view"), ("uint8",))
                .and_then(|x| x.cast_into::<PyUntypedArray>().map_err(PyErr::from))
                .map_err(py_error)?;
            let t = elements::<u8>(&bytes, DType::UInt8)?;
            let (_, shape, data) = t.into_parts();
            Tensor::from_bytes(DType::Bool, shape, data)
        }
        DType::Float16 => {
            let bits = a
                .call_method1(intern!(py, "view"), ("uint16",))
                .and_then(|x| x.cast_into::<PyUntypedArray>().map_err(PyErr::from))
                .map_err(py_error)?;
            let (_, shape, data) = elements::<u16>(&bits, DType::UInt16)?.into_parts();
            Tensor::from_bytes(DType::Float16, shape, data)
        }
        DType::Int8 => elements::<i8>(a, dtype),
        DType::Int16 => elements::<i16>(a, dtype),
        DType::Int32 => elements::<i32>(a, dtype),
        DType::Int64 => elements::<i64>(a, dtype),
        DType::UInt8 => elements::<u8>(a, dtype),
        DType::UInt16 => elements::<u16>(a, dtype),
        DType::UInt32 => elements::<u32>(a, dtype),
        DType::UInt64 => elements::<u64>(a, dtype),
        DType::Float32 => elements::<f32>(a, dtype),
        DType::Float64 => elements::<f64>(a, dtype),
    }
}

fn typed_array<'py, T: numpy::Element + gymwire_proto::tensor::Element>(
    py: Python<'py>,
    t: &Tensor,
) -> PyResult<Bound<'py, PyAny>> {
    let values: Vec<T> = t.to_vec().map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))?;
    Ok(PyArray::from_vec(py, values).reshape(t.shape())?.into_any())
}

/// A tensor as a new, writable ndarray of its dtype and shape (0-d stays 0-d).
pub(crate) fn tensor_to_array<'py>(py: Python<'py>, t: &Tensor) -> PyResult<Bound<'py, PyAny>> {
    match t.dtype() {
        DType::Bool => {
            let values: Vec<bool> = t.bytes().iter().map(|&b| b != 0).collect();
            Ok(PyArray::from_vec(py, values).reshape(t.shape())?.into_any())
        }
        DType::Float16 => {
            let bits: Vec<u16> = t.bytes().chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
            let a = PyArray::from_vec(py, bits).reshape(t.shape())?;
            a.call_method1(intern!(py, "view"), ("float16",))
        }
        DType::Int8 => typed_array::<i8>(py, t),
        DType::Int16 => typed_array::<i16>(py, t),
        DType::Int32 => typed_array::<i32>(py, t),
        DType::Int64 => typed_array::<i64>(py, t),
        DType::UInt8 => typed_array::<u8>(py, t),
        DType::UInt16 => typed_array::<u16>(py, t),
        DType::UInt32 => typed_array::<u32>(py, t),
        DType::UInt64 => typed_array::<u64>(py, t),
        DType::Float32 => typed_array::<f32>(py, t),
        DType::Float64 => typed_array::<f64>(py, t),
    }
}

/// Whether `x` is a NumPy scalar (`numpy.generic`).
fn is_numpy_scalar(x: &Bound<'_, PyAny>) -> bool {
    let py = x.py();
    numpy_generic(py).is_ok_and(|g| x.is_instance(g).unwrap_or(false))
}

fn numpy_generic(py: Python<'_>) -> PyResult<&Bound<'_, PyAny>> {
    static GENERIC: pyo3::sync::PyOnceLock<Py<PyAny>> = pyo3::sync::PyOnceLock::new();
    GENERIC.get_or_try_init(py, || Ok(py.import("numpy")?.getattr("generic")?.unbind())).map(|g| g.bind(py))
}

fn numpy_asarray(py: Python<'_>) -> PyResult<&Bound<'_, PyAny>> {
    static ASARRAY: pyo3::sync::PyOnceLock<Py<PyAny>> = pyo3::sync::PyOnceLock::new();
    ASARRAY.get_or_try_init(py, || Ok(py.import("numpy")?.getattr("asarray")?.unbind())).map(|g| g.bind(py))
}

/// Any Python object as a value (observations, info entries, options); see the module docs.
pub(crate) fn value_from_py(x: &Bound<'_, PyAny>) -> Result<Value> {
    let py = x.py();
    // Most frequent first: arrays (observations), then Python floats (info entries).
    if let Ok(a) = x.cast::<PyUntypedArray>() {
        return array_to_tensor(a).map(Value::Tensor);
    }
    // Python scalars travel marked as such, so that a Python peer gives back the same type.
    let python = |t: Tensor| t.into_python_scalar().map(Value::Tensor);
    if let Ok(f) = x.cast_exact::<PyFloat>() {
        return python(Tensor::scalar(f.value()));
    }
    if x.is_none() {
        return Ok(Value::None);
    }
    if x.is_instance_of::<PyBool>() {
        return python(Tensor::from_bools(Vec::new(), &[x.is_truthy().map_err(py_error)?])?);
    }
    if x.is_instance_of::<PyInt>() {
        return match x.extract::<i64>() {
            Ok(v) => python(Tensor::scalar(v)),
            Err(_) => match x.extract::<u64>() {
                Ok(v) => python(Tensor::scalar(v)),
                Err(_) => Err(Error::InvalidArgument(format!(
                    "the integer {} does not fit in 64 bits",
                    x.repr().map(|r| r.to_string()).unwrap_or_default()
                ))),
            },
        };
    }
    if let Ok(f) = x.cast::<PyFloat>() {
        // A float subclass (not np.float64, an ndarray-like scalar handled below): a Python float.
        if !is_numpy_scalar(x) {
            return python(Tensor::scalar(f.value()));
        }
    }
    if let Ok(s) = x.cast::<PyString>() {
        return Ok(Value::Text(s.to_str().map_err(py_error)?.to_string()));
    }
    if is_numpy_scalar(x) {
        let a = numpy_asarray(py).and_then(|f| f.call1((x,))).map_err(py_error)?;
        let a = a.cast::<PyUntypedArray>().map_err(|e| Error::InvalidArgument(e.to_string()))?;
        return array_to_tensor(a).map(Value::Tensor);
    }
    if let Ok(d) = x.cast::<PyDict>() {
        return dict_items(d.iter()).map(Value::Dict);
    }
    if let Ok(t) = x.cast::<PyTuple>() {
        return t.iter().map(|v| value_from_py(&v)).collect::<Result<_>>().map(Value::Tuple);
    }
    if let Ok(l) = x.cast::<PyList>() {
        return l.iter().map(|v| value_from_py(&v)).collect::<Result<_>>().map(Value::List);
    }
    if let Ok(m) = x.cast::<PyMapping>() {
        let items = m.items().map_err(py_error)?;
        let pairs = items
            .iter()
            .map(|kv| kv.extract::<(Bound<'_, PyAny>, Bound<'_, PyAny>)>())
            .collect::<PyResult<Vec<_>>>()
            .map_err(py_error)?;
        return dict_items(pairs.into_iter()).map(Value::Dict);
    }
    Ok(Value::Text(x.repr().map_err(py_error)?.to_string()))
}

fn dict_items<'py>(items: impl Iterator<Item = (Bound<'py, PyAny>, Bound<'py, PyAny>)>) -> Result<Dict> {
    let mut out = Vec::new();
    for (k, v) in items {
        let key = match k.cast::<PyString>() {
            Ok(s) => s.to_str().map_err(py_error)?.to_string(),
            Err(_) => k.str().map_err(py_error)?.to_string(),
        };
        let value = value_from_py(&v).map_err(|e| Error::InvalidArgument(format!("[{key:?}]: {}", detail(&e))))?;
        out.push((key, value));
    }
    Ok(out.into_iter().collect())
}

/// A mapping (info, options) as a dict; `None` is the empty dict.
pub(crate) fn dict_from_py(x: &Bound<'_, PyAny>) -> Result<Dict> {
    if x.is_none() {
        return Ok(Dict::new());
    }
    match value_from_py(x)? {
        Value::Dict(d) => Ok(d),
        _ => Err(Error::InvalidArgument(format!(
            "expected a dict, got {}",
            x.get_type().name().map(|n| n.to_string()).unwrap_or_default()
        ))),
    }
}

/// A value as the Python object the wire's rules give it without a space: arrays (0-d tensors
/// as NumPy scalars), dicts, tuples, strings.
pub(crate) fn value_to_py<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    match v {
        Value::Tensor(t) if t.python_scalar() => python_scalar(py, t),
        Value::Tensor(t) if t.shape().is_empty() => tensor_to_array(py, t)?.get_item(PyTuple::empty(py)),
        Value::Tensor(t) => tensor_to_array(py, t),
        Value::Dict(d) => dict_to_py(py, d).map(Bound::into_any),
        Value::Tuple(items) => {
            let objs = items.iter().map(|x| value_to_py(py, x)).collect::<PyResult<Vec<_>>>()?;
            Ok(PyTuple::new(py, objs)?.into_any())
        }
        Value::Text(s) => Ok(PyString::new(py, s).into_any()),
        Value::None => Ok(py.None().into_bound(py)),
        Value::List(items) => {
            let objs = items.iter().map(|x| value_to_py(py, x)).collect::<PyResult<Vec<_>>>()?;
            Ok(PyList::new(py, objs)?.into_any())
        }
    }
}

/// A tensor marked as a Python scalar as that Python `bool`, `int` or `float`.
fn python_scalar<'py>(py: Python<'py>, t: &Tensor) -> PyResult<Bound<'py, PyAny>> {
    Ok(match t.dtype() {
        DType::Bool => PyBool::new(py, t.bytes()[0] != 0).to_owned().into_any(),
        DType::Int64 => t.to_vec::<i64>().map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))?[0]
            .into_pyobject(py)?
            .into_any(),
        DType::UInt64 => t.to_vec::<u64>().map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))?[0]
            .into_pyobject(py)?
            .into_any(),
        _ => PyFloat::new(py, t.get_f64(0)).into_any(),
    })
}

/// A dict as a Python dict, in order.
pub(crate) fn dict_to_py<'py>(py: Python<'py>, d: &Dict) -> PyResult<Bound<'py, PyDict>> {
    let out = PyDict::new(py);
    for (k, v) in d.iter() {
        out.set_item(k, value_to_py(py, v)?)?;
    }
    Ok(out)
}

/// A value of `space` as what a Gymnasium env of that space takes or returns: arrays for Box,
/// MultiDiscrete and MultiBinary (0-d too), NumPy integer scalars for Discrete, dicts in the
/// value's key order, tuples, strings; Python scalars stay Python scalars.
pub(crate) fn value_to_py_in<'py>(py: Python<'py>, space: &Space, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    match (space, v) {
        (_, Value::Tensor(t)) if t.python_scalar() => python_scalar(py, t),
        (Space::Discrete { .. }, Value::Tensor(t)) => tensor_to_array(py, t)?.get_item(PyTuple::empty(py)),
        (Space::Dict(entries), Value::Dict(d)) => {
            // In the value's own order, as it was sent; a key the space lacks (an env's
            // observation out of its space) decodes without one.
            let out = PyDict::new(py);
            for (k, x) in d.iter() {
                let v = match entries.iter().find(|(name, _)| name == k) {
                    Some((_, s)) => value_to_py_in(py, s, x)?,
                    None => value_to_py(py, x)?,
                };
                out.set_item(k, v)?;
            }
            Ok(out.into_any())
        }
        (Space::Tuple(spaces), Value::Tuple(items)) if spaces.len() == items.len() => {
            let objs = spaces.iter().zip(items).map(|(s, x)| value_to_py_in(py, s, x)).collect::<PyResult<Vec<_>>>()?;
            Ok(PyTuple::new(py, objs)?.into_any())
        }
        (_, Value::Tensor(t)) => tensor_to_array(py, t),
        _ => value_to_py(py, v),
    }
}

/// `numpy.asarray(x, T).ravel()`'s elements (a Box's bounds, a MultiDiscrete's nvec).
fn elements_as<T: numpy::Element>(x: &Bound<'_, PyAny>, dtype: DType) -> Result<Vec<T>> {
    let py = x.py();
    let a = numpy_asarray(py)
        .and_then(|f| f.call1((x, dtype.name())))
        .and_then(|a| a.call_method0(intern!(py, "ravel")))
        .map_err(py_error)?;
    let a = a.cast::<PyArrayDyn<T>>().map_err(|e| Error::InvalidArgument(e.to_string()))?;
    a.to_vec().map_err(|e| Error::InvalidArgument(e.to_string()))
}

/// A space attribute's elements as float64 (a Box's bounds).
fn attr_f64s(space: &Bound<'_, PyAny>, attr: &str) -> Result<Vec<f64>> {
    elements_as::<f64>(&space.getattr(attr).map_err(py_error)?, DType::Float64)
}

/// A space attribute's elements as int64 (a MultiDiscrete's nvec and start).
fn attr_i64s(space: &Bound<'_, PyAny>, attr: &str) -> Result<Vec<i64>> {
    elements_as::<i64>(&space.getattr(attr).map_err(py_error)?, DType::Int64)
}

fn space_dtype(space: &Bound<'_, PyAny>) -> Result<DType> {
    let py = space.py();
    let d = space.getattr(intern!(py, "dtype")).map_err(py_error)?;
    let descr = numpy::PyArrayDescr::new(py, &d).map_err(py_error)?;
    dtype_of(&descr)
        .ok_or_else(|| Error::InvalidArgument(format!("{space} has dtype {d}, which cannot travel on the wire")))
}

fn shape_of(space: &Bound<'_, PyAny>) -> Result<Vec<usize>> {
    space.getattr("shape").and_then(|s| s.extract::<Vec<usize>>()).map_err(py_error)
}

/// A Gymnasium space as the core's space.
///
/// Errors for spaces the protocol does not carry (Graph, Sequence, OneOf, subclasses it
/// cannot read), naming the space.
pub(crate) fn space_from_py(space: &Bound<'_, PyAny>) -> Result<Space> {
    let py = space.py();
    let spaces = py.import("gymnasium.spaces").map_err(py_error)?;
    let is = |name: &str| -> Result<bool> {
        let cls = spaces.getattr(name).map_err(py_error)?;
        space.is_instance(&cls).map_err(py_error)
    };
    let named = |e: Error| Error::InvalidArgument(format!("{space}: {}", detail(&e)));
    if is("Box")? {
        let dtype = space_dtype(space)?;
        let shape = shape_of(space)?;
        let (low, high) = (attr_f64s(space, "low")?, attr_f64s(space, "high")?);
        return BoxSpace::new(dtype, shape, low, high).map(Space::Box).map_err(named);
    }
    if is("Discrete")? {
        let n = space.getattr("n").and_then(|n| n.extract::<i64>()).map_err(py_error)?;
        let start = space.getattr("start").and_then(|n| n.extract::<i64>()).map_err(py_error)?;
        return Ok(Space::Discrete { n, start, dtype: space_dtype(space)? });
    }
    if is("MultiDiscrete")? {
        let (nvec, start) = (attr_i64s(space, "nvec")?, attr_i64s(space, "start")?);
        return MultiDiscreteSpace::new(space_dtype(space)?, shape_of(space)?, nvec, start)
            .map(Space::MultiDiscrete)
            .map_err(named);
    }
    if is("MultiBinary")? {
        return Ok(Space::MultiBinary { shape: shape_of(space)? });
    }
    if is("Dict")? {
        let items = space.getattr("spaces").and_then(|s| s.call_method0("items")).map_err(py_error)?;
        let mut out = Vec::new();
        for kv in items.try_iter().map_err(py_error)? {
            let (k, s): (String, Bound<'_, PyAny>) = kv.and_then(|kv| kv.extract()).map_err(py_error)?;
            let sub = space_from_py(&s)?;
            out.push((k, sub));
        }
        return Ok(Space::Dict(out));
    }
    if is("Tuple")? {
        let subs = space.getattr("spaces").map_err(py_error)?;
        let mut out = Vec::new();
        for s in subs.try_iter().map_err(py_error)? {
            out.push(space_from_py(&s.map_err(py_error)?)?);
        }
        return Ok(Space::Tuple(out));
    }
    if is("Text")? {
        let min_length = space.getattr("min_length").and_then(|n| n.extract::<usize>()).map_err(py_error)?;
        let max_length = space.getattr("max_length").and_then(|n| n.extract::<usize>()).map_err(py_error)?;
        let chars: String = space
            .getattr("character_list")
            .and_then(|c| PyString::new(py, "").call_method1("join", (c,)))
            .and_then(|s| s.extract())
            .map_err(py_error)?;
        return Ok(Space::Text { min_length, max_length, charset: chars.chars().collect() });
    }
    Err(Error::InvalidArgument(format!(
        "{space} cannot travel on the wire; expected Box, Discrete, MultiDiscrete, MultiBinary, Dict, Tuple or Text"
    )))
}
