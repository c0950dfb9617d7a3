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
    /// Python's `None` (info entries, reset options; no space has it).
    None,
    /// A Python list (info entries): a sequence that a Python peer gives back as a list, where
    /// [`Value::Tuple`] comes back as a tuple.
    List(Vec<Value>),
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

    /// Makes `dst` equal to `self`, reusing `dst`'s buffers where the two have the same
    /// structure (dtype and shape, keys, lengths): keeping a copy of each step's observation
    /// then allocates nothing after the first step.
    pub fn copy_into(&self, dst: &mut Value) {
        match (self, dst) {
            (Value::Tensor(s), Value::Tensor(d)) if s.dtype() == d.dtype() && s.shape() == d.shape() => {
                d.bytes_mut().copy_from_slice(s.bytes());
            }
            (Value::Dict(s), Value::Dict(d)) if s.keys().eq(d.keys()) => {
                for ((_, sv), (_, dv)) in s.0.iter().zip(d.0.iter_mut()) {
                    sv.copy_into(dv);
                }
            }
            (Value::Tuple(s), Value::Tuple(d)) if s.len() == d.len() => {
                for (sv, dv) in s.iter().zip(d.iter_mut()) {
                    sv.copy_into(dv);
                }
            }
            (Value::List(s), Value::List(d)) if s.len() == d.len() => {
                for (sv, dv) in s.iter().zip(d.iter_mut()) {
                    sv.copy_into(dv);
                }
            }
            (Value::Text(s), Value::Text(d)) => {
                d.clear();
                d.push_str(s);
            }
            (s, d) => *d = s.clone(),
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
            Value::None => "None".to_string(),
            Value::List(v) => format!("list of {} values", v.len()),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DType;

    #[test]
    fn copy_into_equals_a_clone_and_reuses_matching_buffers() {
        let a = Value::Dict(
            Dict::new()
                .with("x", Value::vector(&[1.0f64, 2.0]))
                .with("t", Value::Tuple(vec![Value::i64(3), Value::Text("ab".into())])),
        );
        let b = Value::Dict(
            Dict::new()
                .with("x", Value::vector(&[5.0f64, 6.0]))
                .with("t", Value::Tuple(vec![Value::i64(4), Value::Text("zzz".into())])),
        );
        let mut dst = b.clone();
        let Value::Dict(d) = &dst else { unreachable!() };
        let before = d.get("x").and_then(Value::as_tensor).unwrap().bytes().as_ptr();
        a.copy_into(&mut dst);
        assert_eq!(dst, a);
        let Value::Dict(d) = &dst else { unreachable!() };
        assert_eq!(d.get("x").and_then(Value::as_tensor).unwrap().bytes().as_ptr(), before, "buffer reused");
        // Another structure (dtype, shape, keys) is replaced outright.
        for other in [
            Value::Tensor(Tensor::from_f64(DType::Float32, vec![2], &[1.0, 2.0]).unwrap()),
            Value::vector(&[1.0f64, 2.0, 3.0]),
            Value::Dict(Dict::new().with("y", Value::f64(1.0))),
            Value::Text("q".into()),
        ] {
            let mut dst = a.clone();
            other.copy_into(&mut dst);
            assert_eq!(dst, other);
        }
    }
}
