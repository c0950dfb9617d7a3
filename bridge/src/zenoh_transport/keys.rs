//! The key space: `gymwire/<namespace>/<env>/<worker>` and its ops (see the module above).

use crate::error::BridgeError;

/// The first chunk of every gymwire key.
pub const KEY_ROOT: &str = "gymwire";

/// An env id as one key chunk: `/` becomes `~`.
pub fn env_chunk(env_id: &str) -> String {
    env_id.replace('/', "~")
}

/// The env id a key chunk stands for.
pub fn env_from_chunk(chunk: &str) -> String {
    chunk.replace('~', "/")
}

/// `gymwire/<namespace>/<env>/<worker>`, checked: no chunk may be empty or hold a wildcard.
pub fn worker_key(namespace: &str, env_id: &str, worker: &str) -> Result<String, BridgeError> {
    for (what, v) in [("namespace", namespace), ("env id", env_id), ("worker id", worker)] {
        if v.is_empty() || v.contains(['*', '$', '?', '#']) || (what != "env id" && v.contains('/')) {
            return Err(BridgeError::Zenoh(format!(
                "{what} {v:?} cannot be a zenoh key chunk: expected a non-empty name without / * $ ? #"
            )));
        }
    }
    Ok(format!("{KEY_ROOT}/{namespace}/{}/{worker}", env_chunk(env_id)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_checked_and_env_ids_round_trip() {
        assert_eq!(worker_key("lab", "gymwire/Robot-v0", "w1").unwrap(), "gymwire/lab/gymwire~Robot-v0/w1");
        assert_eq!(env_from_chunk(&env_chunk("gymwire/Robot-v0")), "gymwire/Robot-v0");
        for (ns, env, w) in [("", "E", "w"), ("a/b", "E", "w"), ("n", "E*", "w"), ("n", "E", "w#")] {
            let e = worker_key(ns, env, w).unwrap_err().to_string();
            assert!(e.contains("cannot be a zenoh key chunk"), "{e}");
        }
        let e =
            super::super::ZenohOptions { mode: Some("server".into()), ..Default::default() }.to_config().unwrap_err();
        assert!(e.to_string().contains("peer, client or router"), "{e}");
    }
}
