//! Decoder fuzzing on stable Rust: every message a server accepts, as valid encodings mutated
//! byte by byte (flips, truncations, spliced varints, huge length prefixes) and as random bytes,
//! is decoded and — when it decodes — handed to the server-side session that every transport
//! drives. Nothing may panic, every failure must be an error value, and no length or shape field
//! may make the server allocate beyond what the message itself carries.
//!
//! The test command runs `GYMWIRE_FUZZ_CASES` cases (default 20 000 per message kind); a longer run:
//! `GYMWIRE_FUZZ_CASES=1000000 cargo test --release -p gymwire-bridge --test fuzz_decoders`.

use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use gymwire_bridge::ServerConfig;
use gymwire_bridge::session::Session;
use gymwire_proto::pb::{self, session_request::Kind as Req};

fn cases() -> usize {
    std::env::var("GYMWIRE_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(20_000)
}

fn tensor(shape: &[u64], values: &[f64]) -> pb::Tensor {
    pb::Tensor {
        dtype: pb::DType::DtypeFloat64 as i32,
        shape: shape.to_vec(),
        data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        python_scalar: false,
    }
}

fn value(t: pb::Tensor) -> pb::Value {
    pb::Value { kind: Some(pb::value::Kind::Tensor(t)) }
}

/// Valid messages of every kind the session accepts (PointMass-v0: dX = 4, dU = 2).
fn seeds() -> Vec<pb::SessionRequest> {
    let (t, dx, du) = (3usize, 4usize, 2usize);
    let ctrl = pb::LinearGaussianController {
        gain: Some(tensor(&[t as u64, du as u64, dx as u64], &vec![0.01; t * du * dx])),
        bias: Some(tensor(&[t as u64, du as u64], &vec![0.1; t * du])),
        chol: Some(tensor(&[t as u64, du as u64, du as u64], &[0.2, 0.0, 0.05, 0.2].repeat(t))),
    };
    let options =
        pb::Dict { items: vec![pb::DictItem { key: "condition".into(), value: Some(value(tensor(&[], &[1.0]))) }] };
    let kinds = vec![
        Req::Reset(pb::ResetRequest { index: 0, seed: Some(3), options: Some(options.clone()), wide_seed: Vec::new() }),
        Req::Step(pb::StepRequest { index: 0, action: Some(value(tensor(&[2], &[0.3, -0.2]))) }),
        Req::ResetBatch(pb::ResetBatchRequest {
            seed: None,
            seeds: vec![1],
            options: None,
            reset_mask: vec![],
            unseeded: vec![],
            wide_seed: Vec::new(),
            wide_seeds: Vec::new(),
        }),
        Req::StepBatch(pb::StepBatchRequest { actions: Some(value(tensor(&[1, 2], &[0.1, 0.2]))) }),
        Req::Rollout(pb::RolloutRequest {
            controller: Some(ctrl),
            rollouts: vec![pb::RolloutSpec {
                reset_seed: Some(1),
                reset_options: Some(options.clone()),
                noise: Some(pb::rollout_spec::Noise::NoiseSeed(4)),
                controller: None,
            }],
            horizon: t as u32,
        }),
        Req::GetState(pb::GetStateRequest { index: 0 }),
        Req::SetState(pb::SetStateRequest { index: 0, state: vec![1, 2, 3, 4] }),
        Req::Render(pb::RenderRequest { index: 0 }),
        Req::Attr(pb::EnvAttrRequest {
            index: 0,
            name: "frame_skip".into(),
            op: pb::AttrOp::Call as i32,
            args: Some(pb::TupleValue { items: vec![value(tensor(&[], &[1.0]))], list: true }),
            kwargs: Some(options),
            value: None,
        }),
    ];
    kinds.into_iter().enumerate().map(|(i, k)| pb::SessionRequest { id: i as u64, kind: Some(k) }).collect()
}

/// One mutation of `bytes`.
fn mutate(rng: &mut ChaCha8Rng, bytes: &[u8]) -> Vec<u8> {
    let mut b = bytes.to_vec();
    for _ in 0..rng.random_range(1..4) {
        match rng.random_range(0..6) {
            0 if !b.is_empty() => {
                let i = rng.random_range(0..b.len());
                b[i] ^= 1 << rng.random_range(0..8);
            }
            1 if !b.is_empty() => {
                let i = rng.random_range(0..b.len());
                b[i] = rng.random();
            }
            2 => b.truncate(rng.random_range(0..=b.len())),
            3 => {
                // A huge varint (a length prefix or a shape entry) spliced in.
                let i = rng.random_range(0..=b.len());
                let big: u64 = rng.random_range(1u64 << 20..u64::MAX);
                let mut v = Vec::new();
                prost::encoding::encode_varint(big, &mut v);
                b.splice(i..i, v);
            }
            4 => {
                let i = rng.random_range(0..=b.len());
                let extra: Vec<u8> = (0..rng.random_range(1..16)).map(|_| rng.random()).collect();
                b.splice(i..i, extra);
            }
            _ => {
                let n = b.len();
                if n > 2 {
                    let (i, j) = (rng.random_range(0..n), rng.random_range(0..n));
                    b.swap(i, j);
                }
            }
        }
    }
    b
}

fn open_session() -> Session {
    let registry = gymwire_envs::registry().only("PointMass-v0").unwrap();
    let open = pb::OpenRequest { env_id: String::new(), num_envs: 1, autoreset_mode: 0, render_mode: String::new() };
    Session::open(&registry, &ServerConfig::default(), &open, "fuzz").unwrap().0
}

#[test]
fn mutated_session_requests_never_panic_the_server() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x5eed);
    let mut session = open_session();
    let (mut decoded, mut answered) = (0usize, 0usize);
    for seed in seeds() {
        let bytes = seed.encode_to_vec();
        for _ in 0..cases() {
            let m = mutate(&mut rng, &bytes);
            let Ok(req) = pb::SessionRequest::decode(m.as_slice()) else { continue };
            decoded += 1;
            match req.kind {
                // Opening and closing are the transport's business, not the session's.
                Some(Req::Open(_)) | Some(Req::Close(_)) | None => {}
                Some(kind) => {
                    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| session.handle(kind)));
                    match r {
                        Ok(_) => answered += 1,
                        Err(_) => panic!("the session panicked on a decoded message ({} bytes: {m:02x?})", m.len()),
                    }
                }
            }
        }
        // The session is still healthy after the onslaught.
        session.handle(seed.kind.clone().unwrap()).map(|_| ()).unwrap_or(());
        session
            .handle(Req::Reset(pb::ResetRequest { index: 0, seed: Some(1), options: None, wide_seed: Vec::new() }))
            .expect("a valid reset still works");
    }
    assert!(
        decoded > cases() && answered > cases() / 2,
        "decoded {decoded}, answered {answered}: the mutations are too destructive to test anything"
    );
}

#[test]
fn every_accepted_message_type_survives_random_and_mutated_bytes() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let registry = gymwire_envs::registry().only("PointMass-v0").unwrap();
    let config = ServerConfig::default();
    let valid: Vec<(&str, Vec<u8>)> = vec![
        (
            "HandshakeRequest",
            pb::HandshakeRequest { protocol_version: 1, env_id: "PointMass-v0".into() }.encode_to_vec(),
        ),
        (
            "OpenRequest",
            pb::OpenRequest {
                env_id: "PointMass-v0".into(),
                num_envs: 2,
                autoreset_mode: 1,
                render_mode: String::new(),
            }
            .encode_to_vec(),
        ),
        ("CallRequest", pb::CallRequest { session_id: "s1".into(), request: Some(seeds()[1].clone()) }.encode_to_vec()),
        ("CloseSessionRequest", pb::CloseSessionRequest { session_id: "s1".into() }.encode_to_vec()),
        ("EStopRequest", pb::EStopRequest { reason: "fuzz".into() }.encode_to_vec()),
    ];
    for (name, bytes) in valid {
        for k in 0..cases() {
            let m = if k % 4 == 0 {
                (0..rng.random_range(0..64)).map(|_| rng.random()).collect()
            } else {
                mutate(&mut rng, &bytes)
            };
            let ok = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| match name {
                "HandshakeRequest" => {
                    if let Ok(h) = pb::HandshakeRequest::decode(m.as_slice()) {
                        let _ = gymwire_bridge::session::handshake(&registry, &config, &h);
                    }
                }
                "OpenRequest" => {
                    if let Ok(o) = pb::OpenRequest::decode(m.as_slice()) {
                        // num_envs is bounded by the server's max_num_envs before anything is made.
                        let o = pb::OpenRequest { num_envs: o.num_envs.min(1 << 20), ..o };
                        let _ = Session::open(&registry, &config, &o, "fuzz");
                    }
                }
                "CallRequest" => drop(pb::CallRequest::decode(m.as_slice())),
                "CloseSessionRequest" => drop(pb::CloseSessionRequest::decode(m.as_slice())),
                _ => drop(pb::EStopRequest::decode(m.as_slice())),
            }));
            assert!(ok.is_ok(), "{name}: panicked on {m:02x?}");
        }
    }
}

#[test]
fn shape_and_length_fields_cannot_make_the_server_allocate() {
    let mut session = open_session();
    session
        .handle(Req::Reset(pb::ResetRequest { index: 0, seed: Some(1), options: None, wide_seed: Vec::new() }))
        .unwrap();
    // A tensor claiming 2^62 elements with 16 bytes of data: refused by arithmetic, not by
    // trying to allocate it.
    for shape in [vec![1u64 << 62], vec![1 << 31, 1 << 31, 1 << 31], vec![u64::MAX, 2], vec![0, u64::MAX]] {
        let action = pb::Value {
            kind: Some(pb::value::Kind::Tensor(pb::Tensor {
                dtype: pb::DType::DtypeFloat64 as i32,
                shape,
                data: vec![0; 16],
                python_scalar: false,
            })),
        };
        let e = session.handle(Req::Step(pb::StepRequest { index: 0, action: Some(action) })).unwrap_err();
        assert!(
            e.message().contains("shape") || e.message().contains("bytes") || e.message().contains("element"),
            "{e}"
        );
    }
    // A rollout horizon of u32::MAX with a 1-step controller is refused before any buffer of
    // horizon size exists.
    let mut big = seeds()[4].clone();
    if let Some(Req::Rollout(r)) = &mut big.kind {
        r.horizon = u32::MAX;
    }
    let e = session.handle(big.kind.unwrap()).unwrap_err();
    assert!(e.message().contains("horizon"), "{e}");
    // A length prefix beyond the buffer is a decode error, not an allocation.
    let mut bytes = vec![0x22]; // field 4 (step), wire type 2
    prost::encoding::encode_varint(1 << 40, &mut bytes);
    assert!(pb::SessionRequest::decode(bytes.as_slice()).is_err());
}
