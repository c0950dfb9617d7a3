//! Session requests added for Python envs, against a native env through the session every
//! transport drives: `attr` (VectorEnv.call/get_attr/set_attr) refuses private names and bad
//! ops and is UNIMPLEMENTED for a Rust env; `unseeded` entries reset without a seed; Python
//! scalars, lists and None cross the wire as themselves.

use gymwire_bridge::ServerConfig;
use gymwire_bridge::session::Session;
use gymwire_proto::convert::{tensor_from_pb, value_from_pb, value_to_pb};
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};
use gymwire_proto::{Code, Tensor, Value};

fn open(n: u32) -> Session {
    let registry = gymwire_envs::registry().only("PointMass-v0").unwrap();
    let open = pb::OpenRequest { env_id: String::new(), num_envs: n, autoreset_mode: 0, render_mode: String::new() };
    Session::open(&registry, &ServerConfig::default(), &open, "t").unwrap().0
}

fn attr(name: &str, op: pb::AttrOp) -> Req {
    Req::Attr(pb::EnvAttrRequest { index: 0, name: name.into(), op: op as i32, args: None, kwargs: None, value: None })
}

#[test]
fn attr_refuses_private_names_and_bad_ops_and_is_unimplemented_for_rust_envs() {
    let mut s = open(1);
    for name in ["", "_private", "__class__"] {
        let e = s.handle(attr(name, pb::AttrOp::Call)).unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{name:?}: {e}");
        assert!(e.message().contains("public name"), "{e}");
    }
    let e = s.handle(attr("x", pb::AttrOp::Unspecified)).unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("not CALL, GET or SET"), "{e}");
    let e = s.handle(attr("x", pb::AttrOp::Set)).unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("needs a value"), "{e}");
    let e = s.handle(attr("dt", pb::AttrOp::Get)).unwrap_err();
    assert_eq!(e.code(), Code::Unimplemented, "{e}");
    assert!(e.message().contains("PointMass-v0") && e.message().contains("Python envs only"), "{e}");
}

fn reset_batch(s: &mut Session, seeds: Vec<u64>, unseeded: Vec<bool>) -> Result<Vec<f64>, gymwire_proto::Error> {
    let r = s.handle(Req::ResetBatch(pb::ResetBatchRequest {
        seed: None,
        seeds,
        options: None,
        reset_mask: vec![],
        unseeded,
        wide_seed: Vec::new(),
        wide_seeds: Vec::new(),
    }))?;
    let Resp::ResetBatch(r) = r else { panic!("not a reset_batch reply") };
    let obs = value_from_pb(r.observations.unwrap()).unwrap();
    Ok(obs.as_tensor().unwrap().to_f64())
}

#[test]
fn unseeded_entries_reset_without_a_seed_and_the_rest_as_seeded() {
    let mut s = open(2);
    let seeded = reset_batch(&mut s, vec![5, 6], vec![]).unwrap();
    let half = seeded.len() / 2;
    let mixed = reset_batch(&mut s, vec![5, 0], vec![false, true]).unwrap();
    assert_eq!(mixed[..half], seeded[..half], "instance 0 is seeded with 5 again");
    let e = reset_batch(&mut s, vec![5, 6], vec![true]).unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("unseeded has 1 entries for 2 seeds"), "{e}");
}

#[test]
fn python_scalars_lists_and_none_survive_the_wire() {
    let scalar = Value::Tensor(Tensor::scalar(3i64).into_python_scalar().unwrap());
    let list = Value::List(vec![scalar.clone(), Value::None]);
    for v in [scalar.clone(), list, Value::None, Value::Tuple(vec![scalar.clone()])] {
        assert_eq!(value_from_pb(value_to_pb(v.clone())).unwrap(), v);
    }
    // Only 0-d bool/int64/uint64/float64 tensors are Python scalars.
    assert!(Tensor::scalar(1.0f32).into_python_scalar().is_err());
    let mut t = gymwire_proto::convert::tensor_to_pb(Tensor::from_slice(vec![2], &[1.0f64, 2.0]).unwrap());
    t.python_scalar = true;
    let e = tensor_from_pb(t).unwrap_err();
    assert!(e.message().contains("a Python scalar is a 0-d"), "{e}");
}

fn reset(seed: Option<u64>, wide_seed: Vec<u8>) -> Req {
    Req::Reset(pb::ResetRequest { index: 0, seed, options: None, wide_seed })
}

#[test]
fn wide_seeds_reach_the_env_and_a_rust_env_refuses_them_by_name() {
    let mut s = open(2);
    // A wide_seed below 2**64 is that u64 seed.
    let narrow = s.handle(reset(Some(7), vec![])).unwrap();
    assert_eq!(s.handle(reset(None, vec![7, 0, 0, 0, 0, 0, 0, 0, 0, 0])).unwrap(), narrow);
    let e = s.handle(reset(None, vec![0, 0, 0, 0, 0, 0, 0, 0, 1])).unwrap_err();
    assert_eq!(e.code(), Code::Unimplemented, "{e}");
    assert!(e.message().contains("takes seeds below 2**64") && e.message().contains("72 bits"), "{e}");
    let e = s.handle(reset(Some(1), vec![1])).unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("both seed and wide_seed"), "{e}");
    // Vector seeds: seed + i is exact, so u64::MAX + 1 is past 2**64 (it used to wrap to 0).
    let batch = |seed: Option<u64>, seeds: Vec<u64>, wide_seeds: Vec<Vec<u8>>| {
        Req::ResetBatch(pb::ResetBatchRequest { seed, seeds, wide_seeds, ..Default::default() })
    };
    let e = s.handle(batch(Some(u64::MAX), vec![], vec![])).unwrap_err();
    assert!(e.message().contains("instance 1") && e.message().contains("below 2**64"), "{e}");
    let e = s.handle(batch(None, vec![1, 2], vec![vec![]])).unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("wide_seeds has 1 entries for 2 seeds"), "{e}");
    let e = s.handle(batch(None, vec![1, 0], vec![vec![], vec![1; 9]])).unwrap_err();
    assert!(e.message().contains("instance 1") && e.message().contains("below 2**64"), "{e}");
}
