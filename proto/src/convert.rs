//! Conversions between the generated wire messages ([`crate::pb`]) and the core types.
//!
//! Decoding validates everything once (dtypes, byte lengths, shapes, unique keys, space
//! invariants) so nothing past the boundary re-checks; tensors move their bytes, never copy them
//! element by element.

use crate::controller::LinearGaussianController;
use crate::dtype::DType;
use crate::env::EnvSpec;
use crate::error::{Error, Result};
use crate::pb;
use crate::rollout::{Noise, RolloutSpec, Trajectory};
use crate::space::{BoxSpace, MultiDiscreteSpace, Space};
use crate::tensor::Tensor;
use crate::value::{Dict, Value};

fn shape_from_pb(shape: &[u64]) -> Result<Vec<usize>> {
    shape
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| Error::InvalidArgument(format!("dimension {d} is too large"))))
        .collect()
}

fn shape_to_pb(shape: &[usize]) -> Vec<u64> {
    shape.iter().map(|&d| d as u64).collect()
}

/// Decodes a wire tensor, checking dtype and byte length.
pub fn tensor_from_pb(t: pb::Tensor) -> Result<Tensor> {
    let tensor = Tensor::from_bytes(DType::from_pb(t.dtype)?, shape_vec_from_pb(t.shape)?, t.data)?;
    if t.python_scalar { tensor.into_python_scalar() } else { Ok(tensor) }
}

/// Encodes a tensor, moving its bytes.
pub fn tensor_to_pb(t: Tensor) -> pb::Tensor {
    let python_scalar = t.python_scalar();
    let (dtype, shape, data) = t.into_parts();
    pb::Tensor { dtype: dtype.to_pb() as i32, shape: shape_vec_to_pb(shape), data, python_scalar }
}

// A shape changes type between the wire (u64) and the core (usize) on every tensor of every
// step; where the two have one layout the vector itself is reused, so that conversion costs
// no allocation.
#[cfg(target_pointer_width = "64")]
fn shape_vec_from_pb(shape: Vec<u64>) -> Result<Vec<usize>> {
    Ok(bytemuck::allocation::cast_vec(shape))
}

#[cfg(not(target_pointer_width = "64"))]
fn shape_vec_from_pb(shape: Vec<u64>) -> Result<Vec<usize>> {
    shape_from_pb(&shape)
}

#[cfg(target_pointer_width = "64")]
fn shape_vec_to_pb(shape: Vec<usize>) -> Vec<u64> {
    bytemuck::allocation::cast_vec(shape)
}

#[cfg(not(target_pointer_width = "64"))]
fn shape_vec_to_pb(shape: Vec<usize>) -> Vec<u64> {
    shape_to_pb(&shape)
}

/// Decodes a wire value.
pub fn value_from_pb(v: pb::Value) -> Result<Value> {
    use pb::value::Kind;
    match v.kind {
        Some(Kind::Tensor(t)) => tensor_from_pb(t).map(Value::Tensor),
        Some(Kind::Dict(d)) => dict_from_pb(d).map(Value::Dict),
        Some(Kind::Tuple(t)) => {
            let items = t.items.into_iter().map(value_from_pb).collect::<Result<_>>()?;
            Ok(if t.list { Value::List(items) } else { Value::Tuple(items) })
        }
        Some(Kind::Text(s)) => Ok(Value::Text(s)),
        Some(Kind::None(_)) => Ok(Value::None),
        None => Err(Error::InvalidArgument("value is empty; expected a tensor, dict, tuple, text or none".into())),
    }
}

/// Decodes an optional wire value; absent is an error naming `what`.
pub fn required_value(v: Option<pb::Value>, what: &str) -> Result<Value> {
    value_from_pb(v.ok_or_else(|| Error::InvalidArgument(format!("{what} is missing")))?)
}

/// Encodes a value.
pub fn value_to_pb(v: Value) -> pb::Value {
    use pb::value::Kind;
    let kind = match v {
        Value::Tensor(t) => Kind::Tensor(tensor_to_pb(t)),
        Value::Dict(d) => Kind::Dict(dict_to_pb(d)),
        Value::Tuple(items) => {
            Kind::Tuple(pb::TupleValue { items: items.into_iter().map(value_to_pb).collect(), list: false })
        }
        Value::List(items) => {
            Kind::Tuple(pb::TupleValue { items: items.into_iter().map(value_to_pb).collect(), list: true })
        }
        Value::Text(s) => Kind::Text(s),
        Value::None => Kind::None(pb::NoneValue {}),
    };
    pb::Value { kind: Some(kind) }
}

/// Decodes a wire dict; duplicate keys are an error.
pub fn dict_from_pb(d: pb::Dict) -> Result<Dict> {
    let mut out = Dict::new();
    for item in d.items {
        if out.get(&item.key).is_some() {
            return Err(Error::InvalidArgument(format!("dict key {:?} appears twice", item.key)));
        }
        let v = required_value(item.value, &format!("value of dict key {:?}", item.key))?;
        out.insert(item.key, v);
    }
    Ok(out)
}

/// Decodes an optional wire dict (absent = empty).
pub fn opt_dict_from_pb(d: Option<pb::Dict>) -> Result<Dict> {
    d.map(dict_from_pb).transpose().map(Option::unwrap_or_default)
}

/// Encodes a dict.
pub fn dict_to_pb(d: Dict) -> pb::Dict {
    pb::Dict {
        items: d.into_entries().into_iter().map(|(key, v)| pb::DictItem { key, value: Some(value_to_pb(v)) }).collect(),
    }
}

fn int_vec(t: Option<pb::Tensor>, what: &str) -> Result<(DType, Vec<usize>, Vec<i64>)> {
    let t = tensor_from_pb(t.ok_or_else(|| Error::InvalidArgument(format!("{what} is missing")))?)?;
    if !t.dtype().is_integer() {
        return Err(Error::InvalidArgument(format!("{what} has dtype {}, expected an integer dtype", t.dtype())));
    }
    let v = t.to_f64().into_iter().map(|x| x as i64).collect();
    Ok((t.dtype(), t.shape().to_vec(), v))
}

/// Decodes a wire space, checking its invariants.
pub fn space_from_pb(s: pb::Space) -> Result<Space> {
    use pb::space::Kind;
    match s.kind {
        Some(Kind::Box(b)) => {
            let dtype = DType::from_pb(b.dtype)?;
            let shape = shape_from_pb(&b.shape)?;
            let bound = |t: Option<pb::Tensor>, which: &str| -> Result<Vec<f64>> {
                let t = tensor_from_pb(t.ok_or_else(|| Error::InvalidArgument(format!("Box {which} is missing")))?)?;
                if t.dtype() != dtype || t.shape() != shape.as_slice() {
                    return Err(Error::InvalidArgument(format!(
                        "Box {which} must have the Box's dtype {dtype} and shape {:?}, got {} {:?}",
                        shape,
                        t.dtype(),
                        t.shape()
                    )));
                }
                Ok(t.to_f64())
            };
            let (low, high) = (bound(b.low, "low")?, bound(b.high, "high")?);
            BoxSpace::new(dtype, shape, low, high).map(Space::Box)
        }
        Some(Kind::Discrete(d)) => {
            if d.n < 1 {
                return Err(Error::InvalidArgument(format!("Discrete n = {} must be at least 1", d.n)));
            }
            let dtype = if d.dtype == 0 { DType::Int64 } else { DType::from_pb(d.dtype)? };
            Ok(Space::Discrete { n: d.n, start: d.start, dtype })
        }
        Some(Kind::MultiDiscrete(m)) => {
            let (dtype, shape, nvec) = int_vec(m.nvec, "MultiDiscrete nvec")?;
            let start = match m.start {
                Some(t) => int_vec(Some(t), "MultiDiscrete start")?.2,
                None => vec![0; nvec.len()],
            };
            MultiDiscreteSpace::new(dtype, shape, nvec, start).map(Space::MultiDiscrete)
        }
        Some(Kind::MultiBinary(m)) => Ok(Space::MultiBinary { shape: shape_from_pb(&m.shape)? }),
        Some(Kind::Dict(d)) => {
            let mut items: Vec<(String, Space)> = Vec::with_capacity(d.items.len());
            for it in d.items {
                if items.iter().any(|(k, _)| *k == it.key) {
                    return Err(Error::InvalidArgument(format!("DictSpace key {:?} appears twice", it.key)));
                }
                let s = it
                    .space
                    .ok_or_else(|| Error::InvalidArgument(format!("DictSpace key {:?} has no space", it.key)))?;
                items.push((it.key, space_from_pb(s)?));
            }
            Ok(Space::Dict(items))
        }
        Some(Kind::Tuple(t)) => t.spaces.into_iter().map(space_from_pb).collect::<Result<_>>().map(Space::Tuple),
        Some(Kind::Text(t)) => {
            let charset: Vec<char> = t.charset.chars().collect();
            if t.min_length > t.max_length || charset.is_empty() {
                return Err(Error::InvalidArgument(format!(
                    "Text space needs min_length <= max_length and a charset, got {}..{} with {} characters",
                    t.min_length,
                    t.max_length,
                    charset.len()
                )));
            }
            Ok(Space::Text { min_length: t.min_length as usize, max_length: t.max_length as usize, charset })
        }
        None => Err(Error::InvalidArgument("space is empty".into())),
    }
}

/// Encodes a space.
pub fn space_to_pb(s: &Space) -> pb::Space {
    use pb::space::Kind;
    let kind = match s {
        Space::Box(b) => Kind::Box(pb::BoxSpace {
            dtype: b.dtype().to_pb() as i32,
            shape: shape_to_pb(b.shape()),
            low: Some(tensor_to_pb(Tensor::from_f64(b.dtype(), b.shape().to_vec(), b.low()).expect("valid box"))),
            high: Some(tensor_to_pb(Tensor::from_f64(b.dtype(), b.shape().to_vec(), b.high()).expect("valid box"))),
        }),
        Space::Discrete { n, start, dtype } => {
            Kind::Discrete(pb::DiscreteSpace { n: *n, start: *start, dtype: dtype.to_pb() as i32 })
        }
        Space::MultiDiscrete(m) => {
            let t = |v: &[i64]| {
                let f: Vec<f64> = v.iter().map(|&x| x as f64).collect();
                Some(tensor_to_pb(Tensor::from_f64(m.dtype(), m.shape().to_vec(), &f).expect("valid")))
            };
            Kind::MultiDiscrete(pb::MultiDiscreteSpace { nvec: t(m.nvec()), start: t(m.start()) })
        }
        Space::MultiBinary { shape } => Kind::MultiBinary(pb::MultiBinarySpace { shape: shape_to_pb(shape) }),
        Space::Dict(items) => Kind::Dict(pb::DictSpace {
            items: items
                .iter()
                .map(|(k, s)| pb::DictSpaceItem { key: k.clone(), space: Some(space_to_pb(s)) })
                .collect(),
        }),
        Space::Tuple(items) => Kind::Tuple(pb::TupleSpace { spaces: items.iter().map(space_to_pb).collect() }),
        Space::Text { min_length, max_length, charset } => Kind::Text(pb::TextSpace {
            min_length: *min_length as u32,
            max_length: *max_length as u32,
            charset: charset.iter().collect(),
        }),
    };
    pb::Space { kind: Some(kind) }
}

/// Decodes an env spec.
pub fn spec_from_pb(s: pb::EnvSpec) -> Result<EnvSpec> {
    let space = |s: Option<pb::Space>, what: &str| -> Result<Space> {
        space_from_pb(s.ok_or_else(|| Error::InvalidArgument(format!("env spec has no {what}")))?)
    };
    let metadata = if s.metadata_json.is_empty() {
        serde_json::Map::new()
    } else {
        match serde_json::from_str(&s.metadata_json) {
            Ok(serde_json::Value::Object(m)) => m,
            Ok(_) | Err(_) => {
                return Err(Error::InvalidArgument("env spec metadata_json is not a JSON object".into()));
            }
        }
    };
    Ok(EnvSpec {
        id: s.id,
        observation_space: space(s.observation_space, "observation_space")?,
        action_space: space(s.action_space, "action_space")?,
        dt: s.dt,
        max_episode_steps: s.max_episode_steps,
        render_modes: s.render_modes,
        render_fps: s.render_fps,
        metadata,
        reward_threshold: s.reward_threshold,
        nondeterministic: s.nondeterministic,
    })
}

/// Encodes an env spec.
pub fn spec_to_pb(s: &EnvSpec) -> pb::EnvSpec {
    pb::EnvSpec {
        id: s.id.clone(),
        observation_space: Some(space_to_pb(&s.observation_space)),
        action_space: Some(space_to_pb(&s.action_space)),
        dt: s.dt,
        max_episode_steps: s.max_episode_steps,
        render_modes: s.render_modes.clone(),
        render_fps: s.render_fps,
        metadata_json: serde_json::Value::Object(s.metadata.clone()).to_string(),
        reward_threshold: s.reward_threshold,
        nondeterministic: s.nondeterministic,
    }
}

fn f64_tensor(t: Option<pb::Tensor>, what: &str, shape: &[usize]) -> Result<Vec<f64>> {
    let t = tensor_from_pb(t.ok_or_else(|| Error::InvalidArgument(format!("{what} is missing")))?)?;
    if t.dtype() != DType::Float64 || t.shape() != shape {
        return Err(Error::InvalidArgument(format!(
            "{what} must be float64 of shape {shape:?}, got {} of shape {:?}",
            t.dtype(),
            t.shape()
        )));
    }
    t.to_vec::<f64>()
}

/// Decodes a controller for an env with state dimension `dx`; its T and dU come from the bias
/// tensor's shape `[T, dU]`.
pub fn controller_from_pb(c: pb::LinearGaussianController, dx: usize) -> Result<LinearGaussianController> {
    let bias_t = tensor_from_pb(c.bias.ok_or_else(|| Error::InvalidArgument("controller bias k is missing".into()))?)?;
    let [t, du] = bias_t.shape() else {
        return Err(Error::InvalidArgument(format!(
            "controller bias k must have shape [T, dU], got {:?}",
            bias_t.shape()
        )));
    };
    let (t, du) = (*t, *du);
    if bias_t.dtype() != DType::Float64 {
        return Err(Error::InvalidArgument(format!("controller bias k must be float64, got {}", bias_t.dtype())));
    }
    let gain = f64_tensor(c.gain, "controller gain K", &[t, du, dx])?;
    let chol = f64_tensor(c.chol, "controller chol L", &[t, du, du])?;
    LinearGaussianController::new(t, dx, du, gain, bias_t.to_vec()?, chol)
}

/// Encodes a controller.
pub fn controller_to_pb(c: &LinearGaussianController) -> pb::LinearGaussianController {
    let (t, du, dx) = (c.horizon(), c.du(), c.dx());
    let f = |shape: Vec<usize>, v: &[f64]| Some(tensor_to_pb(Tensor::from_slice(shape, v).expect("valid controller")));
    pb::LinearGaussianController {
        gain: f(vec![t, du, dx], c.gain()),
        bias: f(vec![t, du], c.bias()),
        chol: f(vec![t, du, du], c.chol()),
    }
}

/// Decodes a rollout spec (controller override returned separately).
pub fn rollout_spec_from_pb(
    s: pb::RolloutSpec,
    horizon: usize,
    du: usize,
) -> Result<(RolloutSpec, Option<pb::LinearGaussianController>)> {
    use pb::rollout_spec::Noise as N;
    let noise = match s.noise {
        None => Noise::Zero,
        Some(N::NoiseSeed(seed)) => Noise::Seed(seed),
        Some(N::NoiseValues(t)) => Noise::Values(f64_tensor(Some(t), "rollout noise", &[horizon, du])?),
    };
    Ok((
        RolloutSpec { reset_seed: s.reset_seed, reset_options: opt_dict_from_pb(s.reset_options)?, noise },
        s.controller,
    ))
}

/// Encodes a rollout spec.
pub fn rollout_spec_to_pb(
    s: &RolloutSpec,
    horizon: usize,
    du: usize,
    controller: Option<&LinearGaussianController>,
) -> pb::RolloutSpec {
    use pb::rollout_spec::Noise as N;
    pb::RolloutSpec {
        reset_seed: s.reset_seed,
        reset_options: Some(dict_to_pb(s.reset_options.clone())),
        noise: match &s.noise {
            Noise::Zero => None,
            Noise::Seed(seed) => Some(N::NoiseSeed(*seed)),
            Noise::Values(v) => {
                Some(N::NoiseValues(tensor_to_pb(Tensor::from_slice(vec![horizon, du], v).expect("noise shape"))))
            }
        },
        controller: controller.map(controller_to_pb),
    }
}

/// Encodes a trajectory.
pub fn trajectory_to_pb(t: Trajectory) -> pb::Trajectory {
    let m = |rows: usize, cols: usize, v: Vec<f64>| {
        Some(tensor_to_pb(Tensor::from_slice(vec![rows, cols], &v).expect("trajectory shape")))
    };
    pb::Trajectory {
        length: t.length as u32,
        states: m(t.length + 1, t.dx, t.states),
        commanded_actions: m(t.length, t.du, t.commanded_actions),
        applied_actions: m(t.length, t.du, t.applied_actions),
        rewards: t.rewards,
        terminated: t.terminated,
        truncated: t.truncated,
        noise: m(t.length, t.du, t.noise),
        reset_info: Some(dict_to_pb(t.reset_info)),
        final_info: Some(dict_to_pb(t.final_info)),
        index: t.index as u32,
    }
}

/// Decodes a trajectory for an env with dimensions `dx`, `du`, checking every shape.
pub fn trajectory_from_pb(t: pb::Trajectory, dx: usize, du: usize) -> Result<Trajectory> {
    let n = t.length as usize;
    if t.rewards.len() != n {
        return Err(Error::InvalidArgument(format!("trajectory has {} rewards for length {n}", t.rewards.len())));
    }
    Ok(Trajectory {
        length: n,
        dx,
        du,
        states: f64_tensor(t.states, "trajectory states", &[n + 1, dx])?,
        commanded_actions: f64_tensor(t.commanded_actions, "trajectory commanded_actions", &[n, du])?,
        applied_actions: f64_tensor(t.applied_actions, "trajectory applied_actions", &[n, du])?,
        rewards: t.rewards,
        terminated: t.terminated,
        truncated: t.truncated,
        noise: f64_tensor(t.noise, "trajectory noise", &[n, du])?,
        reset_info: opt_dict_from_pb(t.reset_info)?,
        final_info: opt_dict_from_pb(t.final_info)?,
        index: t.index as usize,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    #[test]
    fn descriptor_set_decodes_and_names_the_service() {
        let fds = prost_types_free_decode(pb::FILE_DESCRIPTOR_SET);
        assert!(fds.contains("gymwire.v1"), "package missing");
        assert!(fds.contains("EnvService"), "service missing");
        assert!(fds.contains("RobotService"), "robot service missing");
    }

    // The descriptor set is a protobuf message; decoding its raw strings is enough to show it is
    // intact without pulling in prost-types.
    fn prost_types_free_decode(bytes: &[u8]) -> String {
        #[derive(Clone, PartialEq, prost::Message)]
        struct Fds {
            #[prost(message, repeated, tag = "1")]
            file: Vec<Fdp>,
        }
        #[derive(Clone, PartialEq, prost::Message)]
        struct Fdp {
            #[prost(string, optional, tag = "1")]
            name: Option<String>,
            #[prost(string, optional, tag = "2")]
            package: Option<String>,
            #[prost(message, repeated, tag = "6")]
            service: Vec<Svc>,
        }
        #[derive(Clone, PartialEq, prost::Message)]
        struct Svc {
            #[prost(string, optional, tag = "1")]
            name: Option<String>,
        }
        let fds = Fds::decode(bytes).expect("descriptor set decodes");
        assert_eq!(fds.file.len(), 6);
        fds.file
            .iter()
            .map(|f| {
                format!(
                    "{:?} {:?} {:?}",
                    f.name,
                    f.package,
                    f.service.iter().map(|s| s.name.clone()).collect::<Vec<_>>()
                )
            })
            .collect()
    }

    #[test]
    fn spaces_roundtrip_through_the_wire() {
        let spaces = [
            Space::box_uniform(DType::Float32, vec![3], f64::NEG_INFINITY, f64::INFINITY).unwrap(),
            Space::Box(
                BoxSpace::new(DType::Int64, vec![2], vec![i64::MIN as f64, 0.0], vec![i64::MAX as f64, 5.0]).unwrap(),
            ),
            Space::Discrete { n: 4, start: -1, dtype: DType::Int64 },
            Space::MultiDiscrete(MultiDiscreteSpace::new(DType::Int32, vec![2], vec![3, 4], vec![0, 1]).unwrap()),
            Space::MultiBinary { shape: vec![2, 2] },
            Space::Dict(vec![("b".into(), Space::discrete(2)), ("a".into(), Space::discrete(3))]),
            Space::Tuple(vec![
                Space::discrete(2),
                Space::Text { min_length: 0, max_length: 3, charset: vec!['x', 'y'] },
            ]),
        ];
        for s in spaces {
            let bytes = space_to_pb(&s).encode_to_vec();
            let back = space_from_pb(pb::Space::decode(bytes.as_slice()).unwrap()).unwrap();
            assert_eq!(back, s);
        }
    }

    #[test]
    fn malformed_values_are_rejected_with_reasons() {
        let t = pb::Tensor {
            dtype: pb::DType::DtypeFloat64 as i32,
            shape: vec![2],
            data: vec![0; 15],
            python_scalar: false,
        };
        let e = tensor_from_pb(t).unwrap_err();
        assert!(e.to_string().contains("needs 16 bytes, got 15"), "{e}");
        let e = tensor_from_pb(pb::Tensor { dtype: 0, shape: vec![], data: vec![], python_scalar: false }).unwrap_err();
        assert!(e.to_string().contains("not a valid DType"), "{e}");
        let dup = pb::Dict {
            items: vec![
                pb::DictItem { key: "a".into(), value: Some(value_to_pb(Value::i64(1))) },
                pb::DictItem { key: "a".into(), value: Some(value_to_pb(Value::i64(2))) },
            ],
        };
        assert!(dict_from_pb(dup).unwrap_err().to_string().contains("appears twice"));
        assert!(value_from_pb(pb::Value { kind: None }).is_err());
    }
}
