//! How many heap allocations one step costs inside the service (decoding and transport aside),
//! counted with dhat's allocator: the handler's step path allocates only what its reply holds
//! (plus whatever the env itself allocates and drops inside its step, counted on the same env
//! in-process). The copy of the observation kept for batched replies reuses its buffers, shapes
//! change type between the wire and the core without a new vector, and the action check reads
//! elements in place.

use gymwire_bridge::grpc_client::step_request;
use gymwire_bridge::{ServerConfig, Service};
use gymwire_proto::Value;
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};

#[global_allocator]
static ALLOC: dhat::Alloc = dhat::Alloc;

fn blocks() -> u64 {
    dhat::HeapStats::get().total_blocks
}

/// Heap blocks the reply owns (its vectors, strings and boxes), counted by cloning it.
fn reply_blocks(resp: &pb::SessionResponse) -> u64 {
    let Some(Resp::Step(s)) = &resp.kind else { panic!("not a step reply: {resp:?}") };
    let before = blocks();
    let copy = s.clone();
    let n = blocks() - before;
    drop(copy);
    n
}

#[test]
fn a_step_allocates_only_what_its_reply_holds() {
    let _profiler = dhat::Profiler::builder().testing().build();
    for env_id in ["PointMass-v0", "Nav2D-v0"] {
        let service = Service::new(gymwire_envs::registry().only(env_id).unwrap(), ServerConfig::default());
        let mut stream = service.open_stream().unwrap();
        let open =
            pb::OpenRequest { env_id: String::new(), num_envs: 1, autoreset_mode: 0, render_mode: String::new() };
        let r = stream.handle(pb::SessionRequest { id: 0, kind: Some(Req::Open(open)) });
        assert!(matches!(r.kind, Some(Resp::Open(_))), "{r:?}");
        let reset = pb::ResetRequest { index: 0, seed: Some(0), options: None, wide_seed: Vec::new() };
        stream.handle(pb::SessionRequest { id: 1, kind: Some(Req::Reset(reset)) });
        let action = Value::vector(&[0.1f64, -0.1]);
        let requests: Vec<pb::SessionRequest> =
            (0..90).map(|i| pb::SessionRequest { id: 2 + i, kind: Some(step_request(0, &action)) }).collect();
        let mut per_step = Vec::new();
        let mut held = Vec::new();
        for req in requests {
            let before = blocks();
            let resp = stream.handle(req);
            per_step.push(blocks() - before);
            held.push(reply_blocks(&resp));
        }
        // What the env allocates itself and drops within its step (scratch vectors, its own
        // bookkeeping) is the env's, not the handler's: the same env, stepped in-process.
        let mut env = gymwire_envs::registry().make(env_id, None).unwrap();
        env.reset(Some(0), &gymwire_proto::Dict::new()).unwrap();
        let mut env_scratch = Vec::new();
        for _ in 0..90 {
            let before = blocks();
            let step = env.step(&action).unwrap();
            let made = blocks() - before;
            let before = blocks();
            let kept = step.clone();
            let returned = blocks() - before;
            env_scratch.push(made - returned);
            drop((step, kept));
        }
        let tail = |v: &[u64]| v[10..].iter().max().copied().unwrap();
        let (steps, reply, scratch) = (tail(&per_step), tail(&held), tail(&env_scratch));
        eprintln!(
            "{env_id}: {steps} allocations per step; the reply holds {reply}, the env's own step drops {scratch}"
        );
        assert!(
            steps <= reply + scratch,
            "{env_id}: a step allocates {steps} blocks: {} beyond its reply ({reply}) and the env's own scratch \
             ({scratch})",
            steps.saturating_sub(reply + scratch)
        );
    }
}
