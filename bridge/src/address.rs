//! Env addresses: `grpc://HOST:PORT` or `grpcs://HOST:PORT` (a server, plaintext or TLS),
//! `tcp://HOST:PORT` or `unix:PATH` (a server's framed fast path), `dmenv://HOST:PORT[/WORLD]`
//! (any dm_env_rpc server), `zenoh:KEYEXPR`,
//! `local:ENV_ID` (in-process) and `spawn:ENV_ID` (a Python server started for the caller).

use std::fmt;

use crate::error::BridgeError;

/// Where an env lives.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Address {
    /// A gRPC server, `grpc://HOST:PORT`, or over TLS `grpcs://HOST:PORT`.
    Grpc {
        /// `HOST:PORT`.
        authority: String,
        /// `grpcs://`: TLS (see [`crate::auth`]).
        tls: bool,
    },
    /// A server's framed fast path, `tcp://HOST:PORT` or `unix:PATH` (see [`crate::framed`]).
    Framed {
        /// Where.
        endpoint: crate::framed::Endpoint,
    },
    /// An env of the native registry in this process, `local:ENV_ID`.
    Local {
        /// The env id.
        env_id: String,
    },
    /// zenoh workers whose liveliness keys match `keyexpr`, `zenoh:<keyexpr>` (e.g.
    /// `zenoh:gymwire/**`; see [`crate::zenoh_transport`]).
    Zenoh {
        /// The key expression.
        keyexpr: String,
    },
    /// A dm_env_rpc server, `dmenv://HOST:PORT` (a world created with default settings) or
    /// `dmenv://HOST:PORT/WORLD` (an existing world joined); see [`crate::dm_env_rpc`].
    DmEnv {
        /// `HOST:PORT`.
        authority: String,
        /// The world to join; `None` creates one.
        world: Option<String>,
    },
    /// A Python server (`gymwire-serve ENV_ID`) started for the caller on a free loopback port
    /// and stopped afterwards, `spawn:ENV_ID` (see [`crate::spawn`]).
    Spawn {
        /// The env id, as `gymwire-serve` takes it (a Gymnasium id, `module:Class`, ...).
        env_id: String,
    },
}

impl Address {
    /// Parses an address, saying which forms are accepted when it is none of them.
    pub fn parse(s: &str) -> Result<Address, BridgeError> {
        let bad = |reason: &str| BridgeError::Address { address: s.to_string(), reason: reason.to_string() };
        let grpc =
            s.strip_prefix("grpc://").map(|r| (r, false)).or_else(|| s.strip_prefix("grpcs://").map(|r| (r, true)));
        if let Some((rest, tls)) = grpc {
            let rest = rest.trim_end_matches('/');
            let (host, port) =
                rest.rsplit_once(':').ok_or_else(|| bad("expected grpc://HOST:PORT, e.g. grpc://127.0.0.1:50051"))?;
            if host.is_empty() || port.parse::<u16>().is_err() {
                return Err(bad("expected grpc://HOST:PORT with a port in 0..=65535"));
            }
            return Ok(Address::Grpc { authority: rest.to_string(), tls });
        }
        if let Some(rest) = s.strip_prefix("dmenv://") {
            let (authority, world) = match rest.split_once('/') {
                Some((a, w)) => (a, (!w.is_empty()).then(|| w.to_string())),
                None => (rest, None),
            };
            let port_ok = authority.rsplit_once(':').is_some_and(|(h, p)| !h.is_empty() && p.parse::<u16>().is_ok());
            if !port_ok {
                return Err(bad("expected dmenv://HOST:PORT or dmenv://HOST:PORT/WORLD, e.g. dmenv://127.0.0.1:30000"));
            }
            return Ok(Address::DmEnv { authority: authority.to_string(), world });
        }
        if s.starts_with("tcp://") || s.starts_with("tls://") || s.starts_with("unix:") {
            return Ok(Address::Framed { endpoint: crate::framed::Endpoint::parse(s)? });
        }
        if let Some(id) = s.strip_prefix("local:") {
            if id.is_empty() {
                return Err(bad("expected local:ENV_ID, e.g. local:Nav2D-v0"));
            }
            return Ok(Address::Local { env_id: id.to_string() });
        }
        if let Some(k) = s.strip_prefix("zenoh:") {
            if k.is_empty() || !k.starts_with(crate::zenoh_transport::KEY_ROOT) {
                return Err(bad(
                    "expected zenoh:<keyexpr> under gymwire/, e.g. zenoh:gymwire/** or zenoh:gymwire/lab/Nav2D-v0/*",
                ));
            }
            return Ok(Address::Zenoh { keyexpr: k.to_string() });
        }
        if let Some(id) = s.strip_prefix("spawn:") {
            if id.is_empty() {
                return Err(bad("expected spawn:ENV_ID, e.g. spawn:gymwire/Reacher3Link-v0"));
            }
            return Ok(Address::Spawn { env_id: id.to_string() });
        }
        Err(bad("expected grpc://HOST:PORT, grpcs://HOST:PORT (TLS), tcp://HOST:PORT, tls://HOST:PORT or unix:PATH \
             (framed), zenoh:KEYEXPR, dmenv://HOST:PORT (dm_env_rpc), local:ENV_ID or spawn:ENV_ID"))
    }
}

impl fmt::Display for Address {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Address::Grpc { authority, tls: false } => write!(f, "grpc://{authority}"),
            Address::Grpc { authority, tls: true } => write!(f, "grpcs://{authority}"),
            Address::Framed { endpoint } => write!(f, "{endpoint}"),
            Address::Local { env_id } => write!(f, "local:{env_id}"),
            Address::DmEnv { authority, world: None } => write!(f, "dmenv://{authority}"),
            Address::DmEnv { authority, world: Some(w) } => write!(f, "dmenv://{authority}/{w}"),
            Address::Spawn { env_id } => write!(f, "spawn:{env_id}"),
            Address::Zenoh { keyexpr } => write!(f, "zenoh:{keyexpr}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_rejects() {
        assert_eq!(
            Address::parse("grpc://127.0.0.1:50051").unwrap(),
            Address::Grpc { authority: "127.0.0.1:50051".into(), tls: false }
        );
        assert_eq!(
            Address::parse("grpcs://localhost:7").unwrap(),
            Address::Grpc { authority: "localhost:7".into(), tls: true }
        );
        assert_eq!(Address::parse("grpcs://localhost:7").unwrap().to_string(), "grpcs://localhost:7");
        assert_eq!(Address::parse("zenoh:gymwire/**").unwrap(), Address::Zenoh { keyexpr: "gymwire/**".into() });
        assert!(Address::parse("zenoh:other/**").is_err());
        assert_eq!(Address::parse("local:Nav2D-v0").unwrap(), Address::Local { env_id: "Nav2D-v0".into() });
        assert_eq!(
            Address::parse("dmenv://127.0.0.1:30000/w1").unwrap(),
            Address::DmEnv { authority: "127.0.0.1:30000".into(), world: Some("w1".into()) }
        );
        for bad in ["dmenv://nohost", "dmenv://:5/w"] {
            assert!(Address::parse(bad).is_err(), "{bad}");
        }
        for a in ["tcp://127.0.0.1:5000", "tls://h:5", "unix:/tmp/g.sock", "dmenv://h:1", "dmenv://h:1/w"] {
            assert_eq!(Address::parse(a).unwrap().to_string(), a);
        }
        for bad in ["tcp://nohost", "tcp://h:99999", "unix:"] {
            assert!(Address::parse(bad).is_err(), "{bad}");
        }
        assert_eq!(
            Address::parse("spawn:gymwire/PegInsertion-v0").unwrap(),
            Address::Spawn { env_id: "gymwire/PegInsertion-v0".into() }
        );
        for bad in ["127.0.0.1:50051", "grpc://host", "grpc://h:99999", "local:", "spawn:", "zmq://x"] {
            let e = Address::parse(bad).unwrap_err().to_string();
            assert!(e.contains("expected"), "{bad}: {e}");
        }
    }
}
