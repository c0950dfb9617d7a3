//! [`RemoteEnv`]: a remote env behind the synchronous [`Env`] trait, and [`make_env`], which
//! turns any address into an `Env`.

use std::sync::Mutex;

use gymwire_proto::{Dict, Env, EnvSpec, Error, Result, Step, Tensor, Value};

use crate::address::Address;
use crate::config::ClientConfig;
use crate::error::BridgeError;
use crate::grpc_client::{Client, OpenOptions, Session};

/// A one-instance session on a remote server, usable wherever an [`Env`] is.
///
/// It owns a small tokio runtime (one worker thread) to drive its calls, so it is for
/// synchronous code; do not call it from inside an async task (use [`Session`] there).
pub struct RemoteEnv {
    runtime: tokio::runtime::Runtime,
    // A mutex only so that `get_state(&self)` can make its network call; there is no contention.
    session: Mutex<Option<Session>>,
    spec: EnvSpec,
    supports_state: bool,
    /// The server of a `spawn:` address, stopped after the session closes (fields drop after
    /// `Drop::drop` has closed it).
    server: Option<crate::spawn::SpawnedServer>,
    /// The in-process bridge of a `zenoh:` address, stopped after the session closes.
    bridge: Option<crate::zenoh_transport::LocalBridge>,
}

impl RemoteEnv {
    /// Connects to `grpc://HOST:PORT` and opens `opts`.
    pub fn connect(address: &str, opts: &OpenOptions, config: ClientConfig) -> Result<RemoteEnv, BridgeError> {
        // One background worker keeps the connection serviced between calls (keepalive pings,
        // GOAWAY); a current-thread runtime would only run inside `block_on`, and a user pausing
        // between steps would see the server drop the connection.
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("gymwire-remote-env")
            .enable_all()
            .build()
            .map_err(|e| BridgeError::Connect { addr: address.to_string(), reason: e.to_string() })?;
        let session = runtime.block_on(async {
            let client = Client::connect(address, config).await?;
            Ok::<_, BridgeError>(client.open(opts).await?)
        })?;
        let spec = session.spec().clone();
        let supports_state = session.handshake().has("state");
        Ok(RemoteEnv { runtime, session: Mutex::new(Some(session)), spec, supports_state, server: None, bridge: None })
    }

    /// Opens one instance over the framed fast path (`tcp://HOST:PORT`, `unix:PATH`).
    pub fn connect_framed(
        endpoint: &crate::framed::Endpoint,
        opts: &OpenOptions,
        config: ClientConfig,
    ) -> Result<RemoteEnv, BridgeError> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| BridgeError::Connect { addr: endpoint.to_string(), reason: e.to_string() })?;
        let session = runtime.block_on(Session::open_framed(endpoint, opts, &config))?;
        let spec = session.spec().clone();
        let supports_state = session.handshake().has("state");
        Ok(RemoteEnv { runtime, session: Mutex::new(Some(session)), spec, supports_state, server: None, bridge: None })
    }

    /// Runs `f` on the open session.
    fn with<T>(&self, f: impl AsyncFnOnce(&mut Session) -> Result<T>) -> Result<T> {
        let mut guard = self.session.lock().map_err(|_| Error::Env("RemoteEnv session lock poisoned".into()))?;
        let session = guard.as_mut().ok_or_else(|| Error::FailedPrecondition("the RemoteEnv is closed".into()))?;
        self.runtime.block_on(f(session))
    }
}

impl Env for RemoteEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: Option<u64>, options: &Dict) -> Result<(Value, Dict)> {
        self.with(async |s| s.reset(0, seed, options).await)
    }
    fn step(&mut self, action: &Value) -> Result<Step> {
        self.with(async |s| s.step(0, action).await)
    }
    fn render(&mut self) -> Result<Tensor> {
        self.with(async |s| s.render(0).await)
    }
    fn get_state(&self) -> Result<Vec<u8>> {
        self.with(async |s| s.get_state(0).await)
    }
    fn set_state(&mut self, state: &[u8]) -> Result<()> {
        self.with(async |s| s.set_state(0, state).await)
    }
    fn supports_state(&self) -> bool {
        self.supports_state
    }
    fn close(&mut self) {
        let taken = self.session.lock().ok().and_then(|mut g| g.take());
        if let Some(s) = taken {
            // Best effort: the server closes the instances when the stream ends anyway.
            let _ = self.runtime.block_on(s.close());
        }
    }
}

impl Drop for RemoteEnv {
    fn drop(&mut self) {
        self.close();
    }
}

/// An env for any address: `local:ID` makes one from the native registry in-process,
/// `grpc://HOST:PORT`, `tcp://`, `unix:`, `zenoh:` and `dmenv://` connect, `spawn:` starts a
/// Python server first.
pub fn make_env(address: &str, config: ClientConfig) -> Result<Box<dyn Env>, BridgeError> {
    match Address::parse(address)? {
        Address::Local { env_id } => Ok(gymwire_envs::registry().make(&env_id, None)?),
        a @ Address::Grpc { .. } => Ok(Box::new(RemoteEnv::connect(&a.to_string(), &OpenOptions::default(), config)?)),
        // No keepalive to service between calls: a plain socket needs no background worker.
        Address::Framed { endpoint } => {
            Ok(Box::new(RemoteEnv::connect_framed(&endpoint, &OpenOptions::default(), config)?))
        }
        Address::DmEnv { authority, world } => {
            Ok(Box::new(crate::dm_env_rpc::DmEnvRemote::connect(&authority, world.as_deref(), config)?))
        }
        Address::Spawn { env_id } => {
            let server = crate::spawn::SpawnedServer::start(&env_id, &crate::spawn::SpawnOptions::default())?;
            let mut env = RemoteEnv::connect(server.authority(), &OpenOptions::default(), config)?;
            env.server = Some(server);
            Ok(Box::new(env))
        }
        Address::Zenoh { keyexpr } => {
            let opts = crate::zenoh_transport::ZenohOptions::from_env();
            let bridge = crate::zenoh_transport::LocalBridge::start(&keyexpr, &opts, config.connect_timeout)?;
            let mut env = RemoteEnv::connect(bridge.authority(), &OpenOptions::default(), config)?;
            env.bridge = Some(bridge);
            Ok(Box::new(env))
        }
    }
}
