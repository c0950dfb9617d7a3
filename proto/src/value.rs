//! Values of any space, and the ordered dictionaries used for Dict values, `info` and `options`.

use crate::tensor::{Element, Tensor};

/// One value of a Gymnasium space, or an entry of `info`.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    /// Box, Discrete (0-d), MultiDiscrete, MultiBinary values; numbers in info.
    Tensor(Tensor),
    /// Dict space values, nested info.
    Dict(Dict),
    /// Tuple space values, lists in info.
    Tuple(Vec<Value>),
    /// Text space values, strings in info.
    Text(String),
}

impl Value {
    /// The tensor, if this is one.
    pub fn as_tensor(&self) -> Option<&Tensor> {
        match self {
            Value::Tensor(t) => Some(t),
            _ => None,
        }
    }

    /// A 0-d float64 tensor.
    pub fn f64(v: f64) -> Value {
        Value::Tensor(Tensor::scalar(v))
    }

    /// A 0-d int64 tensor (a Discrete value).
    pub fn i64(v: i64) -> Value {
        Value::Tensor(Tensor::scalar(v))
    }

    /// A 0-d bool tensor.
    pub fn bool(v: bool) -> Value {
        Value::Tensor(Tensor::from_bools(Vec::new(), &[v]).expect("scalar"))
    }

    /// A 1-d tensor of `values`.
    pub fn vector<T: Element>(values: &[T]) -> Value {
        Value::Tensor(Tensor::from_slice(vec![values.len()], values).expect("1-d"))
    }

    /// The scalar as f64, if this is a one-element tensor.
    pub fn scalar_f64(&self) -> Option<f64> {
        match self {
            Value::Tensor(t) if t.numel() == 1 => Some(t.get_f64(0)),
            _ => None,
        }
    }

    /// A short description for error messages: `float64 tensor of shape (2,)`, `Dict`, ...
    pub fn describe(&self) -> String {
        match self {
            Value::Tensor(t) => {
                format!("{} tensor of shape {}", t.dtype(), crate::tensor::format_shape(t.shape()))
            }
            Value::Dict(d) => format!("Dict with keys {:?}", d.keys().collect::<Vec<_>>()),
            Value::Tuple(v) => format!("Tuple of {} values", v.len()),
            Value::Text(s) => format!("Text of {} characters", s.chars().count()),
        }
    }
}

/// An ordered string-keyed map with unique keys (`info`, reset `options`, Dict values).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Dict(Vec<(String, Value)>);

impl Dict {
    /// An empty dict.
    pub fn new() -> Dict {
        Dict(Vec::new())
    }

    /// Sets `key`, replacing an existing entry in place or appending a new one.
    pub fn insert(&mut self, key: impl Into<String>, value: Value) {
        let key = key.into();
        match self.0.iter_mut().find(|(k, _)| *k == key) {
            Some(slot) => slot.1 = value,
            None => self.0.push((key, value)),
        }
    }

    /// Builder form of [`Dict::insert`].
    pub fn with(mut self, key: impl Into<String>, value: Value) -> Dict {
        self.insert(key, value);
        self
    }

    /// The value at `key`.
    pub fn get(&self, key: &str) -> Option<&Value> {
        self.0.iter().find(|(k, _)| k == key).map(|(_, v)| v)
    }

    /// Keys in order.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.0.iter().map(|(k, _)| k.as_str())
    }

    /// Entries in order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Value)> {
        self.0.iter().map(|(k, v)| (k.as_str(), v))
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Consumes into the entries.
    pub fn into_entries(self) -> Vec<(String, Value)> {
        self.0
    }
}

impl FromIterator<(String, Value)> for Dict {
    fn from_iter<I: IntoIterator<Item = (String, Value)>>(iter: I) -> Dict {
        let mut d = Dict::new();
        for (k, v) in iter {
            d.insert(k, v);
        }
        d
    }
}
