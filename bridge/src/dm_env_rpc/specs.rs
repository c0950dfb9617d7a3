//! Gymnasium spaces as dm_env_rpc `TensorSpec`s, and values split into and assembled from them.
//!
//! dm_env_rpc has flat, named tensors where Gymnasium has nested spaces. A space becomes one
//! spec per leaf, named by its path with dm_env_rpc's `.` separator (the one `DmEnvAdaptor`
//! nests by): the observation space under `observation` (`observation`, or `observation.pos`
//! for a Dict key, `observation.0` for a Tuple element), the action space under `action`.
//! Leaves keep the space's dtype (the narrow ones widened, see [`super::tensor`]) and its
//! bounds: Box `low`/`high` (infinite bounds become the type's extreme, or no bound at all when
//! every element is unbounded), Discrete `start … start + n - 1`, MultiDiscrete per element,
//! MultiBinary 0 … 1 (int8); Text is a string scalar.

use gymwire_proto::foreign::dm_env_rpc::v1 as dm;
use gymwire_proto::space::BoxSpace;
use gymwire_proto::{DType, Dict, Error, Result, Space, Tensor, Value};

use super::tensor::{Bound, bound_to_dm, dm_dtype};

/// One leaf of a space: its dm_env_rpc name, its (non-composite) space and its spec.
#[derive(Clone, Debug)]
pub(crate) struct Leaf {
    pub(crate) space: Space,
    pub(crate) spec: dm::TensorSpec,
}

impl Leaf {
    /// The gymwire dtype of the leaf's tensors (`None` for Text).
    pub(crate) fn dtype(&self) -> Option<DType> {
        leaf_dtype(&self.space)
    }

    /// The shape of the leaf's tensors.
    pub(crate) fn shape(&self) -> Vec<usize> {
        match &self.space {
            Space::Box(b) => b.shape().to_vec(),
            Space::MultiDiscrete(m) => m.shape().to_vec(),
            Space::MultiBinary { shape } => shape.clone(),
            _ => Vec::new(),
        }
    }
}

fn leaf_dtype(space: &Space) -> Option<DType> {
    match space {
        Space::Box(b) => Some(b.dtype()),
        Space::Discrete { dtype, .. } => Some(*dtype),
        Space::MultiDiscrete(m) => Some(m.dtype()),
        Space::MultiBinary { .. } => Some(DType::Int8),
        Space::Text { .. } | Space::Dict(_) | Space::Tuple(_) => None,
    }
}

/// The leaves of `space` under the name `root`, in the space's order.
pub(crate) fn leaves(root: &str, space: &Space) -> Vec<Leaf> {
    let mut out = Vec::new();
    collect(root, space, &mut out);
    out
}

fn collect(name: &str, space: &Space, out: &mut Vec<Leaf>) {
    match space {
        Space::Dict(entries) => entries.iter().for_each(|(k, s)| collect(&format!("{name}.{k}"), s, out)),
        Space::Tuple(items) => items.iter().enumerate().for_each(|(i, s)| collect(&format!("{name}.{i}"), s, out)),
        leaf => out.push(Leaf { space: leaf.clone(), spec: leaf_spec(name, leaf) }),
    }
}

fn leaf_spec(name: &str, space: &Space) -> dm::TensorSpec {
    let (shape, dtype, min, max) = match space {
        Space::Box(b) => {
            let dtype = dm_dtype(b.dtype());
            let (min, max) = box_bounds(b, dtype);
            (b.shape().to_vec(), dtype, min, max)
        }
        Space::Discrete { n, start, dtype } => {
            let d = dm_dtype(*dtype);
            (vec![], d, bound_to_dm(d, Bound::Int(vec![*start])), bound_to_dm(d, Bound::Int(vec![start + n - 1])))
        }
        Space::MultiDiscrete(m) => {
            let d = dm_dtype(m.dtype());
            let hi = m.start().iter().zip(m.nvec()).map(|(s, n)| s + n - 1).collect();
            (m.shape().to_vec(), d, bound_to_dm(d, Bound::Int(m.start().to_vec())), bound_to_dm(d, Bound::Int(hi)))
        }
        Space::MultiBinary { shape } => {
            let d = dm::DataType::Int8;
            (shape.clone(), d, bound_to_dm(d, Bound::Int(vec![0])), bound_to_dm(d, Bound::Int(vec![1])))
        }
        Space::Text { .. } => (vec![], dm::DataType::String, None, None),
        Space::Dict(_) | Space::Tuple(_) => unreachable!("composite spaces are split into leaves"),
    };
    dm::TensorSpec {
        name: name.to_string(),
        shape: shape.iter().map(|&d| d as i32).collect(),
        dtype: dtype as i32,
        min,
        max,
    }
}

/// A Box's bounds as spec values. Infinite elements take the type's extreme, which every
/// finite value respects; a side where every element is infinite has no bound.
fn box_bounds(b: &BoxSpace, dtype: dm::DataType) -> (Option<dm::tensor_spec::Value>, Option<dm::tensor_spec::Value>) {
    if dtype == dm::DataType::Bool {
        return (None, None);
    }
    let extreme = match dtype {
        dm::DataType::Float => f64::from(f32::MAX),
        _ => f64::MAX,
    };
    let side = |v: &[f64], sign: f64| {
        if v.iter().all(|x| x.is_infinite()) {
            return None;
        }
        let vals = v.iter().map(|&x| if x.is_infinite() { sign * extreme } else { x }).collect();
        bound_to_dm(dtype, Bound::Float(vals))
    };
    (side(b.low(), -1.0), side(b.high(), 1.0))
}

/// Splits `value` (in `space`) into one value per leaf, in [`leaves`]' order.
pub(crate) fn split(space: &Space, value: Value, out: &mut Vec<Value>) -> Result<()> {
    match (space, value) {
        (Space::Dict(entries), Value::Dict(d)) => {
            let mut d = d.into_entries();
            for (k, s) in entries {
                let i = d
                    .iter()
                    .position(|(dk, _)| dk == k)
                    .ok_or_else(|| Error::Env(format!("the env's observation has no key {k:?} of its Dict space")))?;
                split(s, d.swap_remove(i).1, out)?;
            }
            Ok(())
        }
        (Space::Tuple(items), Value::Tuple(vs)) if vs.len() == items.len() => {
            items.iter().zip(vs).try_for_each(|(s, v)| split(s, v, out))
        }
        (Space::Dict(_) | Space::Tuple(_), v) => {
            Err(Error::Env(format!("the env returned a {} for a composite space", v.describe())))
        }
        (_, v) => {
            out.push(v);
            Ok(())
        }
    }
}

/// Rebuilds a value of `space` from its leaves' values, taken in [`leaves`]' order.
pub(crate) fn assemble(space: &Space, leaves: &mut impl Iterator<Item = Value>) -> Value {
    match space {
        Space::Dict(entries) => {
            let mut d = Dict::new();
            for (k, s) in entries {
                d.insert(k.clone(), assemble(s, leaves));
            }
            Value::Dict(d)
        }
        Space::Tuple(items) => Value::Tuple(items.iter().map(|s| assemble(s, leaves)).collect()),
        _ => leaves.next().expect("one value per leaf"),
    }
}

/// The value an action leaf holds before the client has sent one (dm_env_rpc lets a step
/// leave actions out): zero clipped into a Box, a discrete space's first element, zeros for
/// MultiBinary, the shortest string of the charset's first character for Text.
pub(crate) fn default_value(space: &Space) -> Value {
    match space {
        Space::Box(b) => {
            let v: Vec<f64> = b.low().iter().zip(b.high()).map(|(&l, &h)| 0.0f64.clamp(l.min(h), h.max(l))).collect();
            Value::Tensor(Tensor::from_f64(b.dtype(), b.shape().to_vec(), &v).expect("box shape"))
        }
        Space::Discrete { start, dtype, .. } => {
            Value::Tensor(Tensor::from_f64(*dtype, vec![], &[*start as f64]).expect("scalar"))
        }
        Space::MultiDiscrete(m) => {
            let v: Vec<f64> = m.start().iter().map(|&s| s as f64).collect();
            Value::Tensor(Tensor::from_f64(m.dtype(), m.shape().to_vec(), &v).expect("shape"))
        }
        Space::MultiBinary { shape } => {
            let n = shape.iter().product();
            Value::Tensor(Tensor::from_bytes(DType::Int8, shape.clone(), vec![0; n]).expect("shape"))
        }
        Space::Text { min_length, charset, .. } => {
            Value::Text(charset.first().map(|c| c.to_string().repeat(*min_length)).unwrap_or_default())
        }
        Space::Dict(_) | Space::Tuple(_) => unreachable!("defaults are per leaf"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nested_spaces_become_named_leaves_and_values_round_trip() {
        let space = Space::Dict(vec![
            ("pos".into(), Space::box_uniform(DType::Float32, vec![2], f64::NEG_INFINITY, f64::INFINITY).unwrap()),
            ("mode".into(), Space::Tuple(vec![Space::discrete(3), Space::MultiBinary { shape: vec![2] }])),
        ]);
        let ls = leaves("observation", &space);
        let names: Vec<_> = ls.iter().map(|l| l.spec.name.as_str()).collect();
        assert_eq!(names, ["observation.pos", "observation.mode.0", "observation.mode.1"]);
        assert!(ls[0].spec.min.is_none() && ls[0].spec.max.is_none(), "an unbounded Box has no bounds");
        assert_eq!(ls[1].spec.dtype, dm::DataType::Int64 as i32);
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(3);
        let v = space.sample(&mut rng);
        let mut parts = Vec::new();
        split(&space, v.clone(), &mut parts).unwrap();
        assert_eq!(parts.len(), 3);
        assert_eq!(assemble(&space, &mut parts.into_iter()), v);
    }

    #[test]
    fn defaults_are_in_their_spaces() {
        for s in [
            Space::box_uniform(DType::Float64, vec![3], 0.5, 2.0).unwrap(),
            Space::box_uniform(DType::Float32, vec![2], -1.0, 1.0).unwrap(),
            Space::Discrete { n: 4, start: -2, dtype: DType::Int64 },
            Space::MultiBinary { shape: vec![2, 2] },
            Space::Text { min_length: 2, max_length: 5, charset: vec!['a', 'b'] },
        ] {
            assert!(s.contains(&default_value(&s)), "{s:?}");
        }
    }
}
