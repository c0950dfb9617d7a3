//! Gymnasium spaces: membership, seeded sampling, flattening to f64 vectors, and batching for
//! vector envs — with Gymnasium's semantics, dtypes kept exactly.
//!
//! `flatten` follows `gymnasium.spaces.flatten` (Discrete and MultiDiscrete become one-hot, Text
//! becomes character indices padded with `len(charset)`), always producing `f64` because the
//! flattened observation is the state `x` the controllers and dynamics work in.

use rand::Rng;
use rand_distr::{Distribution, Exp1, StandardNormal};

use crate::dtype::DType;
use crate::error::{Error, Result};
use crate::tensor::{Tensor, format_shape, numel};
use crate::value::{Dict, Value};

/// A Box: values of `shape` and `dtype` with per-element bounds.
#[derive(Clone, Debug, PartialEq)]
pub struct BoxSpace {
    dtype: DType,
    shape: Vec<usize>,
    low: Vec<f64>,
    high: Vec<f64>,
}

impl BoxSpace {
    /// A box with per-element bounds (C order, `numel(shape)` each). Bounds must not be NaN,
    /// `low <= high`, and integer boxes need finite bounds.
    pub fn new(dtype: DType, shape: Vec<usize>, low: Vec<f64>, high: Vec<f64>) -> Result<BoxSpace> {
        let n = numel(&shape).ok_or_else(|| Error::InvalidArgument("Box shape overflows".into()))?;
        if low.len() != n || high.len() != n {
            return Err(Error::InvalidArgument(format!(
                "Box of shape {} needs {n} low and high bounds, got {} and {}",
                format_shape(&shape),
                low.len(),
                high.len()
            )));
        }
        if dtype == DType::Bool {
            return Err(Error::InvalidArgument("Box dtype bool is not supported by Gymnasium".into()));
        }
        for i in 0..n {
            let (l, h) = (low[i], high[i]);
            if l.is_nan() || h.is_nan() || l > h {
                return Err(Error::InvalidArgument(format!(
                    "Box bounds at index {i} are low = {l}, high = {h}; expected low <= high, no NaN"
                )));
            }
            if dtype.is_integer() && (!l.is_finite() || !h.is_finite()) {
                return Err(Error::InvalidArgument(format!(
                    "integer Box ({dtype}) needs finite bounds, index {i} has [{l}, {h}]"
                )));
            }
        }
        Ok(BoxSpace { dtype, shape, low, high })
    }

    /// A box with the same bounds on every element.
    pub fn uniform(dtype: DType, shape: Vec<usize>, low: f64, high: f64) -> Result<BoxSpace> {
        let n = numel(&shape).unwrap_or(0);
        BoxSpace::new(dtype, shape, vec![low; n], vec![high; n])
    }

    /// Element type.
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    /// Shape of values.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    /// Lower bounds, C order.
    pub fn low(&self) -> &[f64] {
        &self.low
    }
    /// Upper bounds, C order.
    pub fn high(&self) -> &[f64] {
        &self.high
    }
    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.low.len()
    }
    /// Both bounds finite everywhere.
    pub fn is_bounded(&self) -> bool {
        self.low.iter().chain(&self.high).all(|b| b.is_finite())
    }
}

/// A MultiDiscrete space: element i in `[start_i, start_i + nvec_i)`.
#[derive(Clone, Debug, PartialEq)]
pub struct MultiDiscreteSpace {
    dtype: DType,
    shape: Vec<usize>,
    nvec: Vec<i64>,
    start: Vec<i64>,
}

impl MultiDiscreteSpace {
    /// Per-element counts and starts (C order); counts must be positive.
    pub fn new(dtype: DType, shape: Vec<usize>, nvec: Vec<i64>, start: Vec<i64>) -> Result<Self> {
        let n = numel(&shape).unwrap_or(usize::MAX);
        if !dtype.is_integer() {
            return Err(Error::InvalidArgument(format!("MultiDiscrete dtype must be an integer, got {dtype}")));
        }
        if nvec.len() != n || start.len() != n {
            return Err(Error::InvalidArgument(format!(
                "MultiDiscrete of shape {} needs {n} nvec and start entries, got {} and {}",
                format_shape(&shape),
                nvec.len(),
                start.len()
            )));
        }
        if let Some(i) = nvec.iter().position(|&k| k <= 0) {
            return Err(Error::InvalidArgument(format!("MultiDiscrete nvec[{i}] = {} must be positive", nvec[i])));
        }
        Ok(MultiDiscreteSpace { dtype, shape, nvec, start })
    }
    /// Element type.
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    /// Shape of values.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    /// Choices per element.
    pub fn nvec(&self) -> &[i64] {
        &self.nvec
    }
    /// Smallest value per element.
    pub fn start(&self) -> &[i64] {
        &self.start
    }
}

/// A Gymnasium space.
#[derive(Clone, Debug, PartialEq)]
pub enum Space {
    /// gymnasium.spaces.Box
    Box(BoxSpace),
    /// gymnasium.spaces.Discrete: `{start, ..., start + n - 1}`.
    Discrete {
        /// Number of elements, ≥ 1.
        n: i64,
        /// Smallest element.
        start: i64,
        /// Integer dtype of values (Gymnasium's default: int64).
        dtype: DType,
    },
    /// gymnasium.spaces.MultiDiscrete
    MultiDiscrete(MultiDiscreteSpace),
    /// gymnasium.spaces.MultiBinary: int8 tensors of 0/1.
    MultiBinary {
        /// Shape of values.
        shape: Vec<usize>,
    },
    /// gymnasium.spaces.Dict, keys in order.
    Dict(Vec<(String, Space)>),
    /// gymnasium.spaces.Tuple
    Tuple(Vec<Space>),
    /// gymnasium.spaces.Text
    Text {
        /// Minimum length in characters.
        min_length: usize,
        /// Maximum length in characters.
        max_length: usize,
        /// Allowed characters, each once.
        charset: Vec<char>,
    },
}

/// Why a value is not exactly in a space.
#[derive(Clone, Debug, PartialEq)]
pub enum Violation {
    /// Right type, dtype and shape, but an element is outside the Box bounds (clippable).
    OutOfBounds(String),
    /// Anything else: wrong kind, dtype, shape, NaN/Inf, an invalid discrete value.
    Invalid(String),
}

impl Violation {
    /// The message.
    pub fn message(&self) -> &str {
        match self {
            Violation::OutOfBounds(m) | Violation::Invalid(m) => m,
        }
    }
    fn prefixed(self, p: &str) -> Violation {
        match self {
            Violation::OutOfBounds(m) => Violation::OutOfBounds(format!("{p}{m}")),
            Violation::Invalid(m) => Violation::Invalid(format!("{p}{m}")),
        }
    }
}

/// Gymnasium's default Text charset: ASCII letters and digits.
pub fn alphanumeric() -> Vec<char> {
    ('a'..='z').chain('A'..='Z').chain('0'..='9').collect()
}

impl Space {
    /// A float Box with the same bounds everywhere.
    pub fn box_uniform(dtype: DType, shape: Vec<usize>, low: f64, high: f64) -> Result<Space> {
        BoxSpace::uniform(dtype, shape, low, high).map(Space::Box)
    }

    /// `Discrete(n)` with Gymnasium's defaults (start 0, int64).
    pub fn discrete(n: i64) -> Space {
        Space::Discrete { n, start: 0, dtype: DType::Int64 }
    }

    /// The Box, if this is one.
    pub fn as_box(&self) -> Option<&BoxSpace> {
        match self {
            Space::Box(b) => Some(b),
            _ => None,
        }
    }

    /// Length of `flatten(value)`.
    pub fn flatdim(&self) -> usize {
        match self {
            Space::Box(b) => b.numel(),
            Space::Discrete { n, .. } => *n as usize,
            Space::MultiDiscrete(m) => m.nvec.iter().map(|&k| k as usize).sum(),
            Space::MultiBinary { shape } => numel(shape).unwrap_or(0),
            Space::Dict(items) => items.iter().map(|(_, s)| s.flatdim()).sum(),
            Space::Tuple(items) => items.iter().map(Space::flatdim).sum(),
            Space::Text { max_length, .. } => *max_length,
        }
    }

    /// `space.contains(value)` as Gymnasium defines it (dtypes that cast safely are accepted).
    pub fn contains(&self, value: &Value) -> bool {
        self.check(value, false).is_ok()
    }

    /// Checks that `value` is in the space with its dtype *exactly* (what a server demands of a
    /// wire action, so bytes are reinterpreted, never cast), all elements finite.
    pub fn check_exact(&self, value: &Value) -> Result<(), Violation> {
        self.check(value, true)
    }

    fn check(&self, value: &Value, exact: bool) -> Result<(), Violation> {
        let inv = |m: String| Err(Violation::Invalid(m));
        match (self, value) {
            (Space::Box(b), Value::Tensor(t)) => {
                check_dtype_shape(t, b.dtype, &b.shape, exact)?;
                // Element by element, not through `to_f64`: the check runs on every step's
                // action and should not allocate.
                let mut first_oob = None;
                for i in 0..t.numel() {
                    let v = t.get_f64(i);
                    if !v.is_finite() && (exact || v.is_nan()) {
                        return inv(format!("element {i} is {v}; expected a finite number"));
                    }
                    if first_oob.is_none() && !(b.low[i] <= v && v <= b.high[i]) {
                        let side = if v < b.low[i] {
                            format!("below low = {}", b.low[i])
                        } else {
                            format!("above high = {}", b.high[i])
                        };
                        first_oob = Some(format!("element {i} = {v} is {side}"));
                    }
                }
                match first_oob {
                    Some(m) => Err(Violation::OutOfBounds(m)),
                    None => Ok(()),
                }
            }
            (Space::Discrete { n, start, dtype }, Value::Tensor(t)) => {
                check_dtype_shape(t, *dtype, &[], exact)?;
                let v = t.get_f64(0);
                if v < *start as f64 || v >= (*start + *n) as f64 {
                    return inv(format!("{v} is not in {{{start}, ..., {}}}", start + n - 1));
                }
                Ok(())
            }
            (Space::MultiDiscrete(m), Value::Tensor(t)) => {
                check_dtype_shape(t, m.dtype, &m.shape, exact)?;
                for i in 0..t.numel() {
                    let v = t.get_f64(i);
                    let (s, k) = (m.start[i] as f64, m.nvec[i] as f64);
                    if v < s || v >= s + k {
                        return inv(format!("element {i} = {v} is not in [{s}, {})", s + k));
                    }
                }
                Ok(())
            }
            (Space::MultiBinary { shape }, Value::Tensor(t)) => {
                check_dtype_shape(t, DType::Int8, shape, exact)?;
                match (0..t.numel()).position(|i| !matches!(t.get_f64(i), 0.0 | 1.0)) {
                    Some(i) => inv(format!("element {i} is {}; expected 0 or 1", t.get_f64(i))),
                    None => Ok(()),
                }
            }
            (Space::Dict(items), Value::Dict(d)) => {
                if d.len() != items.len() || items.iter().any(|(k, _)| d.get(k).is_none()) {
                    return inv(format!(
                        "Dict keys {:?} do not match the space's keys {:?}",
                        d.keys().collect::<Vec<_>>(),
                        items.iter().map(|(k, _)| k.as_str()).collect::<Vec<_>>()
                    ));
                }
                for (k, s) in items {
                    s.check(d.get(k).expect("checked"), exact).map_err(|e| e.prefixed(&format!("[{k:?}]: ")))?;
                }
                Ok(())
            }
            (Space::Tuple(items), Value::Tuple(v)) => {
                if v.len() != items.len() {
                    return inv(format!("Tuple has {} elements, expected {}", v.len(), items.len()));
                }
                for (i, (s, x)) in items.iter().zip(v).enumerate() {
                    s.check(x, exact).map_err(|e| e.prefixed(&format!("[{i}]: ")))?;
                }
                Ok(())
            }
            (Space::Text { min_length, max_length, charset }, Value::Text(s)) => {
                let n = s.chars().count();
                if n < *min_length || n > *max_length {
                    return inv(format!("text has {n} characters, expected {min_length}..={max_length}"));
                }
                match s.chars().find(|c| !charset.contains(c)) {
                    Some(c) => inv(format!("character {c:?} is not in the charset")),
                    None => Ok(()),
                }
            }
            (space, v) => inv(format!("got a {}, expected a value of {space}", v.describe())),
        }
    }

    /// Draws a value as `space.sample()` does (bounded Box: uniform; unbounded: normal; one
    /// bound: shifted exponential; integer Box: floor of uniform on [low, high + 1)).
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Value {
        match self {
            Space::Box(b) => {
                let x: Vec<f64> = (0..b.numel())
                    .map(|i| {
                        let (l, h) = (b.low[i], b.high[i]);
                        let v = if b.dtype.is_integer() {
                            (l + rng.random::<f64>() * (h + 1.0 - l)).floor().min(h)
                        } else {
                            match (l.is_finite(), h.is_finite()) {
                                (true, true) => l + rng.random::<f64>() * (h - l),
                                (false, false) => StandardNormal.sample(rng),
                                (true, false) => l + <Exp1 as Distribution<f64>>::sample(&Exp1, rng),
                                (false, true) => h - <Exp1 as Distribution<f64>>::sample(&Exp1, rng),
                            }
                        };
                        v.clamp(l, h)
                    })
                    .collect();
                Value::Tensor(Tensor::from_f64(b.dtype, b.shape.clone(), &x).expect("shape"))
            }
            Space::Discrete { n, start, dtype } => {
                let v = start + rng.random_range(0..*n);
                Value::Tensor(Tensor::from_f64(*dtype, vec![], &[v as f64]).expect("scalar"))
            }
            Space::MultiDiscrete(m) => {
                let x: Vec<f64> =
                    m.nvec.iter().zip(&m.start).map(|(&k, &s)| (s + rng.random_range(0..k)) as f64).collect();
                Value::Tensor(Tensor::from_f64(m.dtype, m.shape.clone(), &x).expect("shape"))
            }
            Space::MultiBinary { shape } => {
                let x: Vec<i8> = (0..numel(shape).unwrap_or(0)).map(|_| rng.random_range(0..2)).collect();
                Value::Tensor(Tensor::from_slice(shape.clone(), &x).expect("shape"))
            }
            Space::Dict(items) => Value::Dict(items.iter().map(|(k, s)| (k.clone(), s.sample(rng))).collect()),
            Space::Tuple(items) => Value::Tuple(items.iter().map(|s| s.sample(rng)).collect()),
            Space::Text { min_length, max_length, charset } => {
                let len = rng.random_range(*min_length..=*max_length);
                Value::Text((0..len).map(|_| charset[rng.random_range(0..charset.len())]).collect())
            }
        }
    }

    /// `gymnasium.spaces.flatten(space, value)` as an f64 vector of length `flatdim()`.
    /// The value must be in the space (checked).
    pub fn flatten(&self, value: &Value) -> Result<Vec<f64>> {
        let mut out = vec![0.0; self.flatdim()];
        self.flatten_into(value, &mut out)?;
        Ok(out)
    }

    /// [`Space::flatten`] into a preallocated slice of length `flatdim()`: the hot path of
    /// rollouts, allocation-free for Box observations.
    pub fn flatten_into(&self, value: &Value, out: &mut [f64]) -> Result<()> {
        if out.len() != self.flatdim() {
            return Err(Error::InvalidArgument(format!(
                "flatten buffer has {} entries, the space needs {}",
                out.len(),
                self.flatdim()
            )));
        }
        match (self, value) {
            (Space::Box(b), Value::Tensor(t)) if t.shape() == b.shape.as_slice() => t.read_f64(out),
            (Space::Discrete { n, start, .. }, Value::Tensor(t)) if t.numel() == 1 => {
                let i = t.get_f64(0) as i64 - start;
                out.fill(0.0);
                if i < 0 || i >= *n {
                    return Err(Error::InvalidArgument(format!("{} is not in {self}", t.get_f64(0))));
                }
                out[i as usize] = 1.0;
            }
            (Space::MultiDiscrete(m), Value::Tensor(t)) if t.shape() == m.shape.as_slice() => {
                out.fill(0.0);
                let mut off = 0usize;
                for (i, v) in t.to_f64().into_iter().enumerate() {
                    let j = v as i64 - m.start[i];
                    if j < 0 || j >= m.nvec[i] {
                        return Err(Error::InvalidArgument(format!("element {i} = {v} is not in {self}")));
                    }
                    out[off + j as usize] = 1.0;
                    off += m.nvec[i] as usize;
                }
            }
            (Space::MultiBinary { shape }, Value::Tensor(t)) if t.shape() == shape.as_slice() => t.read_f64(out),
            (Space::Dict(items), Value::Dict(d)) => {
                let mut off = 0;
                for (k, s) in items {
                    let v = d.get(k).ok_or_else(|| Error::InvalidArgument(format!("Dict value lacks key {k:?}")))?;
                    let n = s.flatdim();
                    s.flatten_into(v, &mut out[off..off + n])?;
                    off += n;
                }
            }
            (Space::Tuple(items), Value::Tuple(v)) if v.len() == items.len() => {
                let mut off = 0;
                for (s, x) in items.iter().zip(v) {
                    let n = s.flatdim();
                    s.flatten_into(x, &mut out[off..off + n])?;
                    off += n;
                }
            }
            (Space::Text { max_length, charset, .. }, Value::Text(s)) => {
                out.fill(charset.len() as f64);
                for (i, c) in s.chars().enumerate() {
                    let j = charset
                        .iter()
                        .position(|x| *x == c)
                        .filter(|_| i < *max_length)
                        .ok_or_else(|| Error::InvalidArgument(format!("text {s:?} is not in {self}")))?;
                    out[i] = j as f64;
                }
            }
            (space, v) => {
                return Err(Error::InvalidArgument(format!("cannot flatten a {} as {space}", v.describe())));
            }
        }
        Ok(())
    }

    /// `gymnasium.spaces.unflatten(space, x)`: the inverse of [`Space::flatten`]. Box values are
    /// cast to the Box dtype; one-hot blocks take their first nonzero entry.
    pub fn unflatten(&self, x: &[f64]) -> Result<Value> {
        if x.len() != self.flatdim() {
            return Err(Error::InvalidArgument(format!(
                "flat vector has {} entries, {self} needs {}",
                x.len(),
                self.flatdim()
            )));
        }
        let one_hot = |block: &[f64]| {
            block
                .iter()
                .position(|&v| v != 0.0)
                .ok_or_else(|| Error::InvalidArgument("one-hot block has no nonzero entry".to_string()))
        };
        Ok(match self {
            Space::Box(b) => Value::Tensor(Tensor::from_f64(b.dtype, b.shape.clone(), x)?),
            Space::Discrete { start, dtype, .. } => {
                let i = one_hot(x)? as i64 + start;
                Value::Tensor(Tensor::from_f64(*dtype, vec![], &[i as f64])?)
            }
            Space::MultiDiscrete(m) => {
                let mut vals = Vec::with_capacity(m.nvec.len());
                let mut off = 0usize;
                for (&k, &s) in m.nvec.iter().zip(&m.start) {
                    vals.push((one_hot(&x[off..off + k as usize])? as i64 + s) as f64);
                    off += k as usize;
                }
                Value::Tensor(Tensor::from_f64(m.dtype, m.shape.clone(), &vals)?)
            }
            Space::MultiBinary { shape } => Value::Tensor(Tensor::from_f64(DType::Int8, shape.clone(), x)?),
            Space::Dict(items) => {
                let mut off = 0;
                let mut d = Dict::new();
                for (k, s) in items {
                    let n = s.flatdim();
                    d.insert(k.clone(), s.unflatten(&x[off..off + n])?);
                    off += n;
                }
                Value::Dict(d)
            }
            Space::Tuple(items) => {
                let mut off = 0;
                let mut v = Vec::with_capacity(items.len());
                for s in items {
                    let n = s.flatdim();
                    v.push(s.unflatten(&x[off..off + n])?);
                    off += n;
                }
                Value::Tuple(v)
            }
            Space::Text { charset, .. } => Value::Text(
                x.iter()
                    .take_while(|&&v| (v as usize) < charset.len() && v >= 0.0)
                    .map(|&v| charset[v as usize])
                    .collect(),
            ),
        })
    }

    /// `gymnasium.vector.utils.batch_space(space, n)`: the space of `n` stacked values.
    pub fn batch(&self, n: usize) -> Space {
        let tile = |v: &[f64]| v.iter().copied().cycle().take(v.len() * n).collect::<Vec<_>>();
        let with_n = |shape: &[usize]| std::iter::once(n).chain(shape.iter().copied()).collect::<Vec<_>>();
        match self {
            Space::Box(b) => {
                Space::Box(BoxSpace { dtype: b.dtype, shape: with_n(&b.shape), low: tile(&b.low), high: tile(&b.high) })
            }
            Space::Discrete { n: k, start, dtype } => Space::MultiDiscrete(MultiDiscreteSpace {
                dtype: *dtype,
                shape: vec![n],
                nvec: vec![*k; n],
                start: vec![*start; n],
            }),
            Space::MultiDiscrete(m) => Space::MultiDiscrete(MultiDiscreteSpace {
                dtype: m.dtype,
                shape: with_n(&m.shape),
                nvec: m.nvec.iter().copied().cycle().take(m.nvec.len() * n).collect(),
                start: m.start.iter().copied().cycle().take(m.start.len() * n).collect(),
            }),
            Space::MultiBinary { shape } => {
                let k = numel(shape).unwrap_or(0) * n;
                Space::Box(BoxSpace { dtype: DType::Int8, shape: with_n(shape), low: vec![0.0; k], high: vec![1.0; k] })
            }
            Space::Dict(items) => Space::Dict(items.iter().map(|(k, s)| (k.clone(), s.batch(n))).collect()),
            Space::Tuple(items) => Space::Tuple(items.iter().map(|s| s.batch(n)).collect()),
            Space::Text { .. } => Space::Tuple(vec![self.clone(); n]),
        }
    }

    /// `gymnasium.vector.utils.concatenate`: stacks `values` (each in this space) into one value
    /// of `self.batch(values.len())`.
    pub fn concatenate(&self, values: &[&Value]) -> Result<Value> {
        let n = values.len();
        match self {
            Space::Dict(items) => {
                let mut d = Dict::new();
                for (k, s) in items {
                    let parts = values
                        .iter()
                        .map(|v| match v {
                            Value::Dict(d) => {
                                d.get(k).ok_or_else(|| Error::InvalidArgument(format!("value lacks key {k:?}")))
                            }
                            other => {
                                Err(Error::InvalidArgument(format!("expected a Dict, got a {}", other.describe())))
                            }
                        })
                        .collect::<Result<Vec<_>>>()?;
                    d.insert(k.clone(), s.concatenate(&parts)?);
                }
                Ok(Value::Dict(d))
            }
            Space::Tuple(items) => {
                let mut out = Vec::with_capacity(items.len());
                for (i, s) in items.iter().enumerate() {
                    let parts = values
                        .iter()
                        .map(|v| match v {
                            Value::Tuple(t) if t.len() == items.len() => Ok(&t[i]),
                            other => Err(Error::InvalidArgument(format!(
                                "expected a Tuple of {}, got a {}",
                                items.len(),
                                other.describe()
                            ))),
                        })
                        .collect::<Result<Vec<_>>>()?;
                    out.push(s.concatenate(&parts)?);
                }
                Ok(Value::Tuple(out))
            }
            Space::Text { .. } => Ok(Value::Tuple(values.iter().map(|v| (*v).clone()).collect())),
            _ => {
                let mut data = Vec::new();
                let mut first: Option<&Tensor> = None;
                for v in values {
                    let t = v
                        .as_tensor()
                        .ok_or_else(|| Error::InvalidArgument(format!("expected a tensor, got a {}", v.describe())))?;
                    if let Some(f) = first
                        && (f.dtype() != t.dtype() || f.shape() != t.shape())
                    {
                        return Err(Error::InvalidArgument("values to stack differ in dtype or shape".into()));
                    }
                    first.get_or_insert(t);
                    data.extend_from_slice(t.bytes());
                }
                let f = first.ok_or_else(|| Error::InvalidArgument("nothing to stack".into()))?;
                let shape = std::iter::once(n).chain(f.shape().iter().copied()).collect();
                Ok(Value::Tensor(Tensor::from_bytes(f.dtype(), shape, data)?))
            }
        }
    }

    /// `gymnasium.vector.utils.iterate`: splits a batched value of `self.batch(n)` into `n`
    /// values of this space. Errors name the mismatch.
    pub fn iterate(&self, batched: &Value, n: usize) -> Result<Vec<Value>> {
        match (self, batched) {
            (Space::Dict(items), Value::Dict(d)) => {
                let mut out: Vec<Dict> = vec![Dict::new(); n];
                for (k, s) in items {
                    let v = d.get(k).ok_or_else(|| Error::InvalidAction(format!("batched Dict lacks key {k:?}")))?;
                    for (o, x) in out.iter_mut().zip(s.iterate(v, n)?) {
                        o.insert(k.clone(), x);
                    }
                }
                Ok(out.into_iter().map(Value::Dict).collect())
            }
            (Space::Tuple(items), Value::Tuple(t)) if t.len() == items.len() => {
                let mut out: Vec<Vec<Value>> = vec![Vec::with_capacity(items.len()); n];
                for (s, v) in items.iter().zip(t) {
                    for (o, x) in out.iter_mut().zip(s.iterate(v, n)?) {
                        o.push(x);
                    }
                }
                Ok(out.into_iter().map(Value::Tuple).collect())
            }
            (Space::Text { .. }, Value::Tuple(t)) if t.len() == n => Ok(t.clone()),
            (Space::Dict(_) | Space::Tuple(_) | Space::Text { .. }, v) => {
                Err(Error::InvalidAction(format!("got a {}, expected a batch of {n} values of {self}", v.describe())))
            }
            (_, Value::Tensor(t)) => {
                if t.shape().first() != Some(&n) {
                    return Err(Error::InvalidAction(format!(
                        "batched {} has leading dimension {:?}, expected {n} (one row per instance)",
                        Value::Tensor(t.clone()).describe(),
                        t.shape().first()
                    )));
                }
                let row_shape = t.shape()[1..].to_vec();
                let row = t.bytes().len() / n.max(1);
                t.bytes()
                    .chunks_exact(row.max(1))
                    .take(n)
                    .map(|c| Tensor::from_bytes(t.dtype(), row_shape.clone(), c.to_vec()).map(Value::Tensor))
                    .collect()
            }
            (_, v) => {
                Err(Error::InvalidAction(format!("got a {}, expected a batch of {n} values of {self}", v.describe())))
            }
        }
    }
}

fn check_dtype_shape(t: &Tensor, dtype: DType, shape: &[usize], exact: bool) -> Result<(), Violation> {
    let dtype_ok = if exact { t.dtype() == dtype } else { t.dtype().can_cast_safely(dtype) };
    if !dtype_ok {
        return Err(Violation::Invalid(format!("dtype is {}, expected {dtype}", t.dtype())));
    }
    if t.shape() != shape {
        return Err(Violation::Invalid(format!(
            "shape is {}, expected {}",
            format_shape(t.shape()),
            format_shape(shape)
        )));
    }
    Ok(())
}

fn fmt_bounds(v: &[f64]) -> String {
    match v.first() {
        Some(&f) if v.iter().all(|&x| x == f) => format!("{f:?}"),
        _ => format!("{v:?}"),
    }
}

impl std::fmt::Display for Space {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Space::Box(b) => write!(
                f,
                "Box({}, {}, {}, {})",
                fmt_bounds(&b.low),
                fmt_bounds(&b.high),
                format_shape(&b.shape),
                b.dtype
            ),
            Space::Discrete { n, start: 0, .. } => write!(f, "Discrete({n})"),
            Space::Discrete { n, start, .. } => write!(f, "Discrete({n}, start={start})"),
            Space::MultiDiscrete(m) => write!(f, "MultiDiscrete({:?})", m.nvec),
            Space::MultiBinary { shape } => write!(f, "MultiBinary({})", format_shape(shape)),
            Space::Dict(items) => {
                write!(f, "Dict(")?;
                for (i, (k, s)) in items.iter().enumerate() {
                    write!(f, "{}{k:?}: {s}", if i > 0 { ", " } else { "" })?;
                }
                write!(f, ")")
            }
            Space::Tuple(items) => {
                write!(f, "Tuple(")?;
                for (i, s) in items.iter().enumerate() {
                    write!(f, "{}{s}", if i > 0 { ", " } else { "" })?;
                }
                write!(f, ")")
            }
            Space::Text { min_length, max_length, .. } => write!(f, "Text({min_length}, {max_length})"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn mixed() -> Space {
        Space::Dict(vec![
            ("pos".into(), Space::box_uniform(DType::Float32, vec![2], -1.0, 1.0).unwrap()),
            ("mode".into(), Space::Discrete { n: 3, start: 1, dtype: DType::Int64 }),
            (
                "keys".into(),
                Space::MultiDiscrete(MultiDiscreteSpace::new(DType::Int64, vec![2], vec![2, 3], vec![0, 0]).unwrap()),
            ),
            ("bits".into(), Space::MultiBinary { shape: vec![3] }),
            (
                "rest".into(),
                Space::Tuple(vec![
                    Space::discrete(2),
                    Space::Text { min_length: 1, max_length: 4, charset: alphanumeric() },
                ]),
            ),
        ])
    }

    #[test]
    fn samples_are_contained_and_seeded() {
        let s = mixed();
        let mut a = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut b = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..200 {
            let v = s.sample(&mut a);
            assert!(s.contains(&v), "{v:?}");
            assert_eq!(s.check_exact(&v), Ok(()));
            assert_eq!(v, s.sample(&mut b));
        }
    }

    #[test]
    fn flatten_matches_gymnasium_and_roundtrips() {
        let s = mixed();
        let v = Value::Dict(
            Dict::new()
                .with("pos", Value::Tensor(Tensor::from_slice(vec![2], &[0.5f32, -0.25]).unwrap()))
                .with("mode", Value::i64(2))
                .with("keys", Value::Tensor(Tensor::from_slice(vec![2], &[1i64, 2]).unwrap()))
                .with("bits", Value::Tensor(Tensor::from_slice(vec![3], &[1i8, 0, 1]).unwrap()))
                .with("rest", Value::Tuple(vec![Value::i64(1), Value::Text("ab".into())])),
        );
        let x = s.flatten(&v).unwrap();
        // pos(2) + one-hot(3) + one-hot(2)+one-hot(3) + bits(3) + one-hot(2) + text(4)
        assert_eq!(x.len(), s.flatdim());
        assert_eq!(x, vec![0.5, -0.25, 0., 1., 0., 0., 1., 0., 0., 1., 1., 0., 1., 0., 1., 0., 1., 62., 62.]);
        assert_eq!(s.unflatten(&x).unwrap(), v);
    }

    #[test]
    fn float64_is_not_in_float32_box_but_float32_is_in_float64() {
        let b32 = Space::box_uniform(DType::Float32, vec![1], -1.0, 1.0).unwrap();
        let b64 = Space::box_uniform(DType::Float64, vec![1], -1.0, 1.0).unwrap();
        let v64 = Value::vector(&[0.0f64]);
        let v32 = Value::vector(&[0.0f32]);
        assert!(!b32.contains(&v64));
        assert!(b64.contains(&v32));
        assert!(b64.check_exact(&v32).is_err(), "the wire demands the exact dtype");
    }

    #[test]
    fn violations_say_what_and_where() {
        let b = Space::box_uniform(DType::Float64, vec![2], -1.0, 1.0).unwrap();
        assert_eq!(
            b.check_exact(&Value::vector(&[0.0, 2.0])),
            Err(Violation::OutOfBounds("element 1 = 2 is above high = 1".into()))
        );
        let e = b.check_exact(&Value::vector(&[f64::NAN, 0.0])).unwrap_err();
        assert!(matches!(&e, Violation::Invalid(m) if m.contains("NaN")), "{e:?}");
        let e = b.check_exact(&Value::vector(&[0.0])).unwrap_err();
        assert_eq!(e.message(), "shape is (1,), expected (2,)");
        let e = mixed().check_exact(&mixed().sample(&mut rand::rng())).map(|_| ());
        assert!(e.is_ok());
    }

    #[test]
    fn batch_concatenate_iterate_roundtrip() {
        let s = mixed();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let vals: Vec<Value> = (0..3).map(|_| s.sample(&mut rng)).collect();
        let refs: Vec<&Value> = vals.iter().collect();
        let batched = s.concatenate(&refs).unwrap();
        assert!(s.batch(3).contains(&batched), "{batched:?}");
        assert_eq!(s.iterate(&batched, 3).unwrap(), vals);
        assert!(s.iterate(&batched, 2).is_err());
    }
}
