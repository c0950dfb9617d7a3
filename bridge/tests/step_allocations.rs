//! How many heap allocations one step costs inside the service (decoding and transport aside),
//! counted with dhat's allocator: the handler's step path should allocate only what its reply
//! holds.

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
        let reset = pb::ResetRequest { index: 0, seed: Some(0), options: None };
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
        let (steps, reply) = (per_step[10..].iter().max().copied().unwrap(), held[10..].iter().max().copied().unwrap());
        eprintln!("{env_id}: {steps} allocations per step, of which the reply holds {reply}");
        // The service-core issue's target is no allocation beyond the reply; measured here: 5
        // more (the copy of the observation kept for batched replies, two blocks; the shapes
        // converted between the wire's and the core's types on the way in and out). This bound
        // catches any new one until those go.
        const EXTRA_NOW: u64 = 5;
        assert!(
            steps <= reply + EXTRA_NOW,
            "{env_id}: a step allocates {steps} blocks, its reply holds {reply}: more than the {EXTRA_NOW} extra measured"
        );
    }
}
