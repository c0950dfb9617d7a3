//! How to join the zenoh network: a config file, endpoints, a mode, or the environment.

use std::path::PathBuf;

use crate::error::BridgeError;

/// How to join the zenoh network: a config file, or endpoints to connect to and listen on.
#[derive(Clone, Debug, Default)]
pub struct ZenohOptions {
    /// A zenoh config file (JSON5); other fields are applied on top of it.
    pub config_file: Option<PathBuf>,
    /// Endpoints to connect to, e.g. `tcp/127.0.0.1:7447` (a router, or a peer).
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:0`.
    pub listen: Vec<String>,
    /// `peer` (default), `client` or `router`.
    pub mode: Option<String>,
}

impl ZenohOptions {
    /// The zenoh config. With explicit endpoints and no config file, multicast scouting is off:
    /// the endpoints say where the network is, and scouting would join whatever else is on
    /// the LAN.
    pub fn to_config(&self) -> Result<zenoh::Config, BridgeError> {
        let bad = |what: &str, e: zenoh::Error| BridgeError::Zenoh(format!("{what}: {e}"));
        let mut c = match &self.config_file {
            Some(p) => zenoh::Config::from_file(p).map_err(|e| bad(&format!("zenoh config {}", p.display()), e))?,
            None => zenoh::Config::default(),
        };
        let list = |v: &[String]| serde_json::to_string(v).expect("strings serialize");
        if let Some(m) = &self.mode {
            if !["peer", "client", "router"].contains(&m.as_str()) {
                return Err(BridgeError::Zenoh(format!("zenoh mode {m:?}: expected peer, client or router")));
            }
            c.insert_json5("mode", &format!("{m:?}")).map_err(|e| bad("mode", e))?;
        }
        if !self.connect.is_empty() {
            c.insert_json5("connect/endpoints", &list(&self.connect)).map_err(|e| bad("--connect", e))?;
        }
        if !self.listen.is_empty() {
            c.insert_json5("listen/endpoints", &list(&self.listen)).map_err(|e| bad("--zenoh-listen", e))?;
        }
        if self.config_file.is_none() && (!self.connect.is_empty() || !self.listen.is_empty()) {
            c.insert_json5("scouting/multicast/enabled", "false").map_err(|e| bad("scouting", e))?;
        }
        Ok(c)
    }

    /// Opens a zenoh session with this config.
    pub async fn open(&self) -> Result<zenoh::Session, BridgeError> {
        let config = self.to_config()?;
        zenoh::open(config).await.map_err(|e| BridgeError::Zenoh(format!("cannot open a zenoh session: {e}")))
    }
}

impl ZenohOptions {
    /// These options (a tool's flags) over `GYMWIRE_ZENOH_*`: each field left empty here (no
    /// config file, no endpoints, no mode) takes the environment's value; `listen` is a flag's
    /// only. What `gymwire` and `gcl` both resolve their zenoh flags with.
    pub fn or_env(self) -> ZenohOptions {
        let env = ZenohOptions::from_env();
        ZenohOptions {
            config_file: self.config_file.or(env.config_file),
            connect: if self.connect.is_empty() { env.connect } else { self.connect },
            listen: self.listen,
            mode: self.mode.or(env.mode),
        }
    }

    /// Options from `GYMWIRE_ZENOH_CONFIG` (a file), `GYMWIRE_ZENOH_CONNECT` (comma-separated
    /// endpoints) and `GYMWIRE_ZENOH_MODE`: what tools without zenoh flags (`gcl`) use.
    pub fn from_env() -> ZenohOptions {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.trim().is_empty());
        ZenohOptions {
            config_file: var("GYMWIRE_ZENOH_CONFIG").map(PathBuf::from),
            connect: var("GYMWIRE_ZENOH_CONNECT")
                .map(|v| v.split(',').map(|e| e.trim().to_string()).filter(|e| !e.is_empty()).collect())
                .unwrap_or_default(),
            listen: Vec::new(),
            mode: var("GYMWIRE_ZENOH_MODE"),
        }
    }
}
