//! The agent's dm_env_rpc client (`dmenv://`) against the dm_env_rpc face of a gymwire server:
//! the same episodes bit for bit as the env in-process, the spaces round-tripped through the
//! specs, Gymnasium's truncation kept, bad actions refused without a step, one connection per
//! world, and a created world destroyed on close. (DeepMind's own compliance suite runs
//! against the same server in envs/python/tests/test_dm_env_rpc.py.)

use gymwire_bridge::dm_env_rpc::DmEnvRemote;
use gymwire_bridge::{ClientConfig, ServerConfig, make_env};
use gymwire_proto::{Code, Dict, Env, Tensor, Value};

const ENV: &str = "PointMass-v0";

fn server(rt: &tokio::runtime::Runtime) -> gymwire_bridge::RunningServer {
    let registry = gymwire_envs::registry().only(ENV).unwrap();
    rt.block_on(gymwire_bridge::spawn(registry, ServerConfig::default(), "127.0.0.1:0".parse().unwrap())).unwrap()
}

fn world_of(env: &dyn Env) -> String {
    env.spec().id.rsplit_once('/').unwrap().1.to_string()
}

#[test]
fn a_dmenv_world_is_the_local_env_bit_for_bit_up_to_its_truncation() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let srv = server(&rt);
    let mut local = gymwire_envs::registry().make(ENV, None).unwrap();
    let mut remote = make_env(&format!("dmenv://{}", srv.local_addr), ClientConfig::default()).unwrap();
    assert_eq!(remote.spec().action_space, local.spec().action_space);
    assert_eq!(remote.spec().observation_space, local.spec().observation_space);
    let limit = local.spec().max_episode_steps.expect("PointMass has a time limit") as usize;
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(9);
    for seed in [Some(4), None] {
        let (a, _) = local.reset(seed, &Dict::new()).unwrap();
        let (b, _) = remote.reset(seed, &Dict::new()).unwrap();
        assert_eq!(a, b, "reset({seed:?})");
        for t in 1..=limit {
            let action = local.spec().action_space.sample(&mut rng);
            let x = local.step(&action).unwrap();
            let y = remote.step(&action).unwrap();
            assert_eq!(
                (&x.observation, x.reward, x.terminated, x.truncated),
                (&y.observation, y.reward, y.terminated, y.truncated),
                "step {t}"
            );
            if x.terminated || x.truncated {
                assert!(t == limit && x.truncated && !x.terminated, "PointMass ends by its time limit only");
                break;
            }
        }
    }
    drop(remote);
    rt.block_on(srv.shutdown()).unwrap();
}

#[test]
fn bad_actions_are_refused_and_change_nothing() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let srv = server(&rt);
    let authority = srv.local_addr.to_string();
    let mut local = gymwire_envs::registry().make(ENV, None).unwrap();
    let mut remote = DmEnvRemote::connect(&authority, None, ClientConfig::default()).unwrap();
    local.reset(Some(1), &Dict::new()).unwrap();
    remote.reset(Some(1), &Dict::new()).unwrap();
    let space = local.spec().action_space.as_box().unwrap().clone();
    let huge =
        Value::Tensor(Tensor::from_f64(space.dtype(), space.shape().to_vec(), &vec![1e9; space.numel()]).unwrap());
    let e = remote.step(&huge).unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e}");
    assert!(e.to_string().contains("invalid action"), "{e}");
    let zero =
        Value::Tensor(Tensor::from_f64(space.dtype(), space.shape().to_vec(), &vec![0.0; space.numel()]).unwrap());
    let (x, y) = (local.step(&zero).unwrap(), remote.step(&zero).unwrap());
    // dm_env_rpc has no info: the rest must agree.
    assert_eq!(
        (x.observation, x.reward, x.terminated, x.truncated),
        (y.observation, y.reward, y.terminated, y.truncated)
    );
    drop(remote);
    rt.block_on(srv.shutdown()).unwrap();
}

#[test]
fn one_connection_per_world_and_a_created_world_goes_with_its_creator() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let srv = server(&rt);
    let authority = srv.local_addr.to_string();
    let first = DmEnvRemote::connect(&authority, None, ClientConfig::default()).unwrap();
    let world = world_of(&first);
    let e = DmEnvRemote::connect(&authority, Some(&world), ClientConfig::default()).err().expect("second joiner");
    assert!(e.to_string().contains("joined by another connection"), "{e}");
    drop(first);
    let e = DmEnvRemote::connect(&authority, Some(&world), ClientConfig::default()).err().expect("destroyed");
    assert!(e.to_string().contains("does not exist"), "{e}");
    let e = make_env(&format!("dmenv://{authority}/no-such-world"), ClientConfig::default()).err().unwrap();
    assert!(e.to_string().contains("does not exist"), "{e}");
    rt.block_on(srv.shutdown()).unwrap();
}
