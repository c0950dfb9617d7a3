//! The gRPC client: handshake, and sessions over the bidirectional stream (the fast path) or the
//! unary calls, with one typed API for both.

use std::collections::VecDeque;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Streaming;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};

use gymwire_proto::controller::LinearGaussianController;
use gymwire_proto::convert::{self, dict_to_pb, value_to_pb};
use gymwire_proto::pb::env_service_client::EnvServiceClient;
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};
use gymwire_proto::rollout::{RolloutSpec, Trajectory};
use gymwire_proto::validate::ActionBounds;
use gymwire_proto::{Code, Dict, EnvSpec, Error, PROTOCOL_VERSION, Result, Step, Tensor, Value};

use crate::auth::Authorization;
use crate::config::ClientConfig;
use crate::error::BridgeError;
use crate::framed::{Endpoint as Endpoint_, FramedLink};

/// What a server said in its handshake, decoded and validated.
#[derive(Clone, Debug)]
pub struct Handshake {
    /// Protocol version (1).
    pub protocol_version: u32,
    /// Optional features offered.
    pub capabilities: Vec<String>,
    /// The env.
    pub spec: EnvSpec,
    /// Instances per session by default (or in this session, after open).
    pub num_envs: u32,
    /// Most instances per session.
    pub max_num_envs: u32,
    /// What per-step calls do with out-of-bounds actions.
    pub action_bounds: ActionBounds,
    /// Every env id served.
    pub env_ids: Vec<String>,
    /// Server implementation.
    pub server: String,
    /// Largest message the server decodes.
    pub max_message_bytes: u64,
}

impl Handshake {
    /// Decodes and validates a handshake message.
    pub fn from_pb(h: pb::HandshakeResponse) -> Result<Handshake> {
        if h.protocol_version != PROTOCOL_VERSION {
            return Err(Error::FailedPrecondition(format!(
                "server speaks protocol version {}, this client speaks {PROTOCOL_VERSION}",
                h.protocol_version
            )));
        }
        let action_bounds = match pb::ActionBoundsPolicy::try_from(h.action_bounds) {
            Ok(pb::ActionBoundsPolicy::ActionBoundsReject) => ActionBounds::Reject,
            Ok(pb::ActionBoundsPolicy::ActionBoundsClip) => ActionBounds::Clip,
            _ => {
                return Err(Error::InvalidArgument(format!(
                    "handshake action_bounds {} is not reject or clip",
                    h.action_bounds
                )));
            }
        };
        let spec =
            convert::spec_from_pb(h.spec.ok_or_else(|| Error::InvalidArgument("handshake has no env spec".into()))?)?;
        Ok(Handshake {
            protocol_version: h.protocol_version,
            capabilities: h.capabilities,
            spec,
            num_envs: h.num_envs,
            max_num_envs: h.max_num_envs,
            action_bounds,
            env_ids: h.env_ids,
            server: h.server,
            max_message_bytes: h.max_message_bytes,
        })
    }

    /// Whether the server offers `capability`.
    pub fn has(&self, capability: &str) -> bool {
        self.capabilities.iter().any(|c| c == capability)
    }
}

/// What to open.
#[derive(Clone, Debug, Default)]
pub struct OpenOptions {
    /// Env id; empty for the server's default.
    pub env_id: String,
    /// Instances; 0 for the server's default.
    pub num_envs: u32,
    /// Autoreset mode of batched steps.
    pub autoreset_mode: pb::AutoresetMode,
    /// `render_mode`, e.g. `rgb_array`.
    pub render_mode: Option<String>,
}

impl OpenOptions {
    /// Options for `env_id` with one instance.
    pub fn env(env_id: impl Into<String>) -> OpenOptions {
        OpenOptions { env_id: env_id.into(), ..Default::default() }
    }

    /// Sets the number of instances.
    pub fn num_envs(mut self, n: u32) -> Self {
        self.num_envs = n;
        self
    }

    /// Sets the autoreset mode.
    pub fn autoreset(mut self, m: pb::AutoresetMode) -> Self {
        self.autoreset_mode = m;
        self
    }

    /// The wire request.
    pub fn to_pb(&self) -> pb::OpenRequest {
        pb::OpenRequest {
            env_id: self.env_id.clone(),
            num_envs: self.num_envs,
            autoreset_mode: self.autoreset_mode as i32,
            render_mode: self.render_mode.clone().unwrap_or_default(),
        }
    }
}

/// A connection to an env server. Cheap to clone; sessions opened from it share the channel.
#[derive(Clone)]
pub struct Client {
    inner: EnvServiceClient<AuthChannel>,
    auth: Authorization,
    channel: Channel,
    config: ClientConfig,
}

/// The channel with the token interceptor.
pub type AuthChannel = InterceptedService<Channel, Authorization>;

/// An error and its sources, one line: TLS failures say what was wrong only in their sources.
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        let t = c.to_string();
        if !s.contains(&t) {
            s.push_str(": ");
            s.push_str(&t);
        }
        cur = c.source();
    }
    s
}

fn unavailable(e: impl std::fmt::Display) -> Error {
    Error::Remote { code: Code::Unavailable, message: e.to_string() }
}

impl Client {
    /// Connects to `HOST:PORT` or `grpc://HOST:PORT` in plaintext, or to `grpcs://HOST:PORT` over
    /// TLS with `config.tls`; sends `config.token` on every call.
    pub async fn connect(address: &str, config: ClientConfig) -> Result<Client, BridgeError> {
        let (authority, tls) = match address.strip_prefix("grpcs://") {
            Some(rest) => (rest, true),
            None => (address.strip_prefix("grpc://").unwrap_or(address), false),
        };
        let authority = authority.trim_end_matches('/');
        let fail = |reason: String| BridgeError::Connect { addr: address.to_string(), reason };
        let scheme = if tls { "https" } else { "http" };
        let mut ep = Endpoint::from_shared(format!("{scheme}://{authority}"))
            .map_err(|e| fail(e.to_string()))?
            .tcp_nodelay(true)
            .connect_timeout(config.connect_timeout)
            // Enforced here as well as sent as grpc-timeout: a server that never answers must
            // not hang the client. For the session stream it bounds the open; each reply's wait
            // is bounded in `Session::recv`.
            .timeout(config.timeout);
        if let Some(iv) = config.keepalive_interval {
            ep = ep
                .http2_keep_alive_interval(iv)
                .keep_alive_timeout(Duration::from_secs(10))
                .keep_alive_while_idle(true);
        }
        if tls {
            let t = config.tls.as_ref().ok_or_else(|| fail(crate::auth::missing_ca("grpcs://")))?;
            let host = authority.rsplit_once(':').map_or(authority, |(h, _)| h);
            ep = ep.tls_config(t.to_tonic(host)).map_err(|e| fail(format!("TLS setup: {e}")))?;
        }
        let channel = ep.connect().await.map_err(|e| fail(error_chain(&e)))?;
        let max = config.max_message_bytes;
        let auth = Authorization::new(config.token.as_ref());
        let inner = EnvServiceClient::with_interceptor(channel.clone(), auth.clone())
            .max_decoding_message_size(max)
            .max_encoding_message_size(max);
        Ok(Client { inner, auth, channel, config })
    }

    /// The generated client, for calls the typed API does not cover (conformance tests). It
    /// carries the token.
    pub fn raw(&self) -> EnvServiceClient<AuthChannel> {
        self.inner.clone()
    }

    /// The token header, for requests made on [`Client::channel`] by hand.
    pub fn authorization(&self) -> &Authorization {
        &self.auth
    }

    /// The underlying channel (health checks, raw calls).
    pub fn channel(&self) -> Channel {
        self.channel.clone()
    }

    /// The client configuration.
    pub fn config(&self) -> &ClientConfig {
        &self.config
    }

    fn request<T>(&self, msg: T) -> tonic::Request<T> {
        self.timed(msg)
    }

    /// A request carrying the client's deadline (the token is added by the channel).
    pub fn timed<T>(&self, msg: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(msg);
        r.set_timeout(self.config.timeout);
        r
    }

    /// The handshake for `env_id` (empty: the server's default env).
    pub async fn handshake(&self, env_id: &str) -> Result<Handshake> {
        let req = self.request(pb::HandshakeRequest { protocol_version: PROTOCOL_VERSION, env_id: env_id.to_string() });
        let resp = self.inner.clone().handshake(req).await?.into_inner();
        Handshake::from_pb(resp)
    }

    /// Opens a session on the bidirectional stream.
    pub async fn open(&self, opts: &OpenOptions) -> Result<Session> {
        let (tx, rx) = mpsc::channel::<pb::SessionRequest>(64);
        tx.send(pb::SessionRequest { id: 0, kind: Some(Req::Open(opts.to_pb())) }).await.map_err(unavailable)?;
        let call = tokio::time::timeout(self.config.timeout, self.inner.clone().session(ReceiverStream::new(rx)))
            .await
            .map_err(|_| Error::Remote {
                code: Code::DeadlineExceeded,
                message: "opening the session timed out".into(),
            })??;
        let mut session = Session {
            link: Link::Stream { tx, rx: call.into_inner() },
            handshake: None,
            session_id: String::new(),
            next_id: 1,
            timeout: self.config.timeout,
        };
        match session.recv().await? {
            Resp::Open(o) => session.opened(o)?,
            other => return Err(unexpected("open", &other)),
        }
        Ok(session)
    }

    /// Opens a server-held session driven by unary calls.
    pub async fn open_unary(&self, opts: &OpenOptions) -> Result<Session> {
        let resp = self.inner.clone().open_session(self.request(opts.to_pb())).await?.into_inner();
        let mut session = Session {
            link: Link::Unary { client: Box::new(self.clone()), ready: VecDeque::new() },
            handshake: None,
            session_id: String::new(),
            next_id: 1,
            timeout: self.config.timeout,
        };
        session.opened(resp)?;
        Ok(session)
    }
}

enum Link {
    Stream {
        tx: mpsc::Sender<pb::SessionRequest>,
        rx: Streaming<pb::SessionResponse>,
    },
    Unary {
        client: Box<Client>,
        ready: VecDeque<Result<Resp>>,
    },
    /// The framed fast path (`tcp://`, `unix:`); requests are written on `send` and flushed
    /// when a reply is awaited, so that pipelined requests share one write.
    Framed(Box<FramedLink>),
}

/// An open session: env instances on the server, driven by typed calls.
///
/// On the stream, [`Session::send`] and [`Session::recv`] pipeline: several requests may be in
/// flight and replies come back one per request, in order.
pub struct Session {
    link: Link,
    handshake: Option<Handshake>,
    session_id: String,
    next_id: u64,
    timeout: Duration,
}

fn unexpected(what: &str, got: &Resp) -> Error {
    let name = match got {
        Resp::Error(_) => "error",
        Resp::Open(_) => "open",
        Resp::Reset(_) => "reset",
        Resp::Step(_) => "step",
        Resp::ResetBatch(_) => "reset_batch",
        Resp::StepBatch(_) => "step_batch",
        Resp::Rollout(_) => "rollout",
        Resp::Render(_) => "render",
        Resp::GetState(_) => "get_state",
        Resp::SetState(_) => "set_state",
        Resp::Close(_) => "close",
        Resp::Attr(_) => "attr",
    };
    Error::Remote { code: Code::Internal, message: format!("server answered a {what} request with a {name} reply") }
}

/// Result of a batched step.
#[derive(Clone, Debug)]
pub struct BatchStep {
    /// Batched observations.
    pub observations: Value,
    /// One per instance.
    pub rewards: Vec<f64>,
    /// One per instance.
    pub terminated: Vec<bool>,
    /// One per instance.
    pub truncated: Vec<bool>,
    /// One per instance.
    pub infos: Vec<Dict>,
}

macro_rules! expect_resp {
    ($resp:expr, $variant:ident, $what:literal) => {
        match $resp {
            Resp::$variant(r) => r,
            other => return Err(unexpected($what, &other)),
        }
    };
}

impl Session {
    /// Opens a session over the framed fast path (`tcp://HOST:PORT`, `unix:PATH`; see
    /// [`crate::framed`]), sending `config.token` first where set.
    pub async fn open_framed(
        endpoint: &Endpoint_,
        opts: &OpenOptions,
        config: &ClientConfig,
    ) -> Result<Session, BridgeError> {
        let link = FramedLink::connect(endpoint, config).await?;
        let mut session = Session {
            link: Link::Framed(Box::new(link)),
            handshake: None,
            session_id: String::new(),
            next_id: 0,
            timeout: config.timeout,
        };
        match session.call(Req::Open(opts.to_pb())).await? {
            Resp::Open(o) => session.opened(o)?,
            other => return Err(unexpected("open", &other).into()),
        }
        Ok(session)
    }

    fn opened(&mut self, o: pb::OpenResponse) -> Result<()> {
        self.session_id = o.session_id;
        self.handshake = Some(Handshake::from_pb(
            o.handshake.ok_or_else(|| Error::InvalidArgument("open reply has no handshake".into()))?,
        )?);
        Ok(())
    }

    /// The handshake of the opened env (num_envs is this session's).
    pub fn handshake(&self) -> &Handshake {
        self.handshake.as_ref().expect("set on open")
    }

    /// The env spec.
    pub fn spec(&self) -> &EnvSpec {
        &self.handshake().spec
    }

    /// The server's id for this session.
    pub fn session_id(&self) -> &str {
        &self.session_id
    }

    /// Sends a request without waiting for its reply; returns its id.
    pub async fn send(&mut self, kind: Req) -> Result<u64> {
        let id = self.next_id;
        self.next_id += 1;
        match &mut self.link {
            Link::Stream { tx, .. } => tx
                .send(pb::SessionRequest { id, kind: Some(kind) })
                .await
                .map_err(|_| unavailable("the session stream is closed"))?,
            Link::Unary { client, ready } => {
                let req = client.request(pb::CallRequest {
                    session_id: self.session_id.clone(),
                    request: Some(pb::SessionRequest { id, kind: Some(kind) }),
                });
                let r = match client.inner.clone().call(req).await {
                    Ok(resp) => {
                        resp.into_inner().kind.ok_or_else(|| Error::InvalidArgument("reply has no result".into()))
                    }
                    Err(s) => Err(s.into()),
                };
                ready.push_back(r);
            }
            Link::Framed(link) => link.send(&pb::SessionRequest { id, kind: Some(kind) }).await?,
        }
        Ok(id)
    }

    /// The next reply, in request order; an in-band error status becomes `Err`.
    pub async fn recv(&mut self) -> Result<Resp> {
        let kind = match &mut self.link {
            Link::Stream { rx, .. } => {
                let msg = tokio::time::timeout(self.timeout, rx.message())
                    .await
                    .map_err(|_| Error::Remote {
                        code: Code::DeadlineExceeded,
                        message: format!("no reply within {:?}", self.timeout),
                    })??
                    .ok_or_else(|| unavailable("the server closed the session stream"))?;
                msg.kind.ok_or_else(|| Error::InvalidArgument("reply has no result".into()))?
            }
            Link::Unary { ready, .. } => ready
                .pop_front()
                .ok_or_else(|| Error::FailedPrecondition("recv without a request in flight".into()))??,
            Link::Framed(link) => {
                link.flush().await?;
                tokio::time::timeout(self.timeout, link.recv())
                    .await
                    .map_err(|_| Error::Remote {
                        code: Code::DeadlineExceeded,
                        message: format!("no reply within {:?}", self.timeout),
                    })??
                    .kind
                    .ok_or_else(|| Error::InvalidArgument("reply has no result".into()))?
            }
        };
        match kind {
            Resp::Error(s) => Err(Error::remote(s.code, s.message)),
            k => Ok(k),
        }
    }

    /// Sends one request and waits for its reply.
    pub async fn call(&mut self, kind: Req) -> Result<Resp> {
        self.send(kind).await?;
        self.recv().await
    }

    /// `env.reset(seed, options)` on instance `index`.
    pub async fn reset(&mut self, index: u32, seed: Option<u64>, options: &Dict) -> Result<(Value, Dict)> {
        let r = expect_resp!(
            self.call(Req::Reset(pb::ResetRequest {
                index,
                seed,
                options: Some(dict_to_pb(options.clone())),
                wide_seed: Vec::new()
            }))
            .await?,
            Reset,
            "reset"
        );
        Ok((convert::required_value(r.observation, "reset observation")?, convert::opt_dict_from_pb(r.info)?))
    }

    /// `env.step(action)` on instance `index`.
    pub async fn step(&mut self, index: u32, action: &Value) -> Result<Step> {
        let r = expect_resp!(self.call(step_request(index, action)).await?, Step, "step");
        step_from_pb(r)
    }

    /// `VectorEnv.reset`: `seed` + i per instance (or explicit `seeds`), masked.
    pub async fn reset_batch(
        &mut self,
        seed: Option<u64>,
        seeds: Vec<u64>,
        options: &Dict,
        reset_mask: Vec<bool>,
    ) -> Result<(Value, Vec<Dict>)> {
        let req = pb::ResetBatchRequest {
            seed,
            seeds,
            options: Some(dict_to_pb(options.clone())),
            reset_mask,
            unseeded: Vec::new(),
            wide_seed: Vec::new(),
            wide_seeds: Vec::new(),
        };
        let r = expect_resp!(self.call(Req::ResetBatch(req)).await?, ResetBatch, "reset_batch");
        let infos = r.infos.into_iter().map(convert::dict_from_pb).collect::<Result<_>>()?;
        Ok((convert::required_value(r.observations, "reset_batch observations")?, infos))
    }

    /// `VectorEnv.step` with batched `actions` (leading dimension num_envs).
    pub async fn step_batch(&mut self, actions: &Value) -> Result<BatchStep> {
        let req = pb::StepBatchRequest { actions: Some(value_to_pb(actions.clone())) };
        let r = expect_resp!(self.call(Req::StepBatch(req)).await?, StepBatch, "step_batch");
        Ok(BatchStep {
            observations: convert::required_value(r.observations, "step_batch observations")?,
            rewards: r.rewards,
            terminated: r.terminated,
            truncated: r.truncated,
            infos: r.infos.into_iter().map(convert::dict_from_pb).collect::<Result<_>>()?,
        })
    }

    /// Server-side rollouts of `horizon` steps: each spec runs with its own controller if given,
    /// else `default`. Trajectories come back in spec order.
    pub async fn rollout(
        &mut self,
        horizon: usize,
        default: Option<&LinearGaussianController>,
        specs: &[(RolloutSpec, Option<&LinearGaussianController>)],
    ) -> Result<Vec<Trajectory>> {
        let req = rollout_request(horizon, default, specs);
        let r = expect_resp!(self.call(Req::Rollout(req)).await?, Rollout, "rollout");
        let (dx, du) = (self.spec().observation_space.flatdim(), self.spec().action_space.flatdim());
        r.trajectories.into_iter().map(|t| convert::trajectory_from_pb(t, dx, du)).collect()
    }

    /// `env.render()` on instance `index`: uint8 `[H, W, 3]`.
    pub async fn render(&mut self, index: u32) -> Result<Tensor> {
        let r = expect_resp!(self.call(Req::Render(pb::RenderRequest { index })).await?, Render, "render");
        convert::tensor_from_pb(r.frame.ok_or_else(|| Error::InvalidArgument("render reply has no frame".into()))?)
    }

    /// Snapshot of instance `index`.
    pub async fn get_state(&mut self, index: u32) -> Result<Vec<u8>> {
        Ok(expect_resp!(self.call(Req::GetState(pb::GetStateRequest { index })).await?, GetState, "get_state").state)
    }

    /// Restores a snapshot on instance `index`.
    pub async fn set_state(&mut self, index: u32, state: &[u8]) -> Result<()> {
        expect_resp!(
            self.call(Req::SetState(pb::SetStateRequest { index, state: state.to_vec() })).await?,
            SetState,
            "set_state"
        );
        Ok(())
    }

    /// Closes the session and its instances.
    pub async fn close(mut self) -> Result<()> {
        expect_resp!(self.call(Req::Close(pb::CloseRequest {})).await?, Close, "close");
        Ok(())
    }
}

/// The wire request of a step.
pub fn step_request(index: u32, action: &Value) -> Req {
    Req::Step(pb::StepRequest { index, action: Some(value_to_pb(action.clone())) })
}

/// Decodes a step reply.
pub fn step_from_pb(r: pb::StepResponse) -> Result<Step> {
    Ok(Step {
        observation: convert::required_value(r.observation, "step observation")?,
        reward: r.reward,
        terminated: r.terminated,
        truncated: r.truncated,
        info: convert::opt_dict_from_pb(r.info)?,
    })
}

/// The wire request of a rollout.
pub fn rollout_request(
    horizon: usize,
    default: Option<&LinearGaussianController>,
    specs: &[(RolloutSpec, Option<&LinearGaussianController>)],
) -> pb::RolloutRequest {
    let du = default.or(specs.first().and_then(|s| s.1)).map_or(0, |c| c.du());
    pb::RolloutRequest {
        controller: default.map(convert::controller_to_pb),
        rollouts: specs.iter().map(|(s, c)| convert::rollout_spec_to_pb(s, horizon, du, *c)).collect(),
        horizon: horizon as u32,
    }
}
