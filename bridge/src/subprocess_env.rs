//! [`SubprocessEnv`]: one env instance hosted by a subprocess on this machine, reached over a
//! blocking framed connection on a Unix socket.
//!
//! This is how a server steps the instances of a Python env in parallel (`gymwire-serve ENV
//! --num-envs N`, as Gymnasium's `AsyncVectorEnv` does with its subprocesses): each instance
//! lives in a worker process of its own, which serves it on the framed path, and the session
//! starts every instance's step ([`Env::step_async`]) before it waits for any
//! ([`Env::step_wait`]). The calls are plain blocking socket I/O, with no runtime of their own,
//! because the server calls its envs from inside its tokio runtime (where a nested runtime
//! cannot block).

use std::cell::RefCell;
use std::io::{BufReader, Read, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};

use prost::Message;

use gymwire_proto::controller::LinearGaussianController;
use gymwire_proto::convert::{self, dict_to_pb, value_to_pb};
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};
use gymwire_proto::rollout::{RolloutSpec, Trajectory};
use gymwire_proto::{Attr, Code, Dict, Env, EnvSpec, Error, Result, Step, Tensor, Value};

use crate::framed::kind;
use crate::grpc_client::{rollout_request, step_from_pb, step_request};

/// A call sent and not yet answered.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum UnderWay {
    Step,
    Reset,
}

/// The connection to the worker.
struct Link {
    reader: BufReader<UnixStream>,
    writer: UnixStream,
    path: PathBuf,
    buf: Vec<u8>,
    scratch: Vec<u8>,
    max: usize,
    next_id: u64,
    /// Why the connection cannot be used any more (the worker exited, a reply was malformed).
    broken: Option<String>,
}

impl Link {
    fn send(&mut self, kind_: Req) -> Result<()> {
        self.check()?;
        let req = pb::SessionRequest { id: self.next_id, kind: Some(kind_) };
        self.next_id += 1;
        self.scratch.clear();
        let n = req.encoded_len() + 1;
        self.scratch.extend_from_slice(&(n as u32).to_le_bytes());
        self.scratch.push(kind::SESSION);
        req.encode(&mut self.scratch).expect("a Vec grows as needed");
        // One write a request: the frame goes out in one segment.
        let sent = self.writer.write_all(&self.scratch);
        sent.map_err(|e| self.fail(format!("sending to it failed: {e}")))
    }

    fn recv(&mut self) -> Result<Resp> {
        self.check()?;
        let mut head = [0u8; 5];
        if let Err(e) = self.reader.read_exact(&mut head) {
            let why = if e.kind() == std::io::ErrorKind::UnexpectedEof {
                "it closed the connection (the worker process exited?)".to_string()
            } else {
                format!("reading its reply failed: {e}")
            };
            return Err(self.fail(why));
        }
        let n = u32::from_le_bytes([head[0], head[1], head[2], head[3]]) as usize;
        if n == 0 || n > self.max + 1 {
            return Err(self.fail(format!("it sent a frame of {n} bytes (limit {})", self.max + 1)));
        }
        self.buf.clear();
        self.buf.resize(n - 1, 0);
        if let Err(e) = self.reader.read_exact(&mut self.buf) {
            return Err(self.fail(format!("reading its reply failed: {e}")));
        }
        match head[4] {
            kind::SESSION_REPLY => match pb::SessionResponse::decode(self.buf.as_slice()) {
                Ok(r) => match r.kind {
                    Some(Resp::Error(s)) => Err(Error::remote(s.code, s.message)),
                    Some(k) => Ok(k),
                    None => Err(self.fail("its reply has no result".into())),
                },
                Err(e) => Err(self.fail(format!("its reply is undecodable: {e}"))),
            },
            kind::STATUS => {
                let s = pb::Status::decode(self.buf.as_slice()).unwrap_or_default();
                Err(self.fail(format!("it refused the connection: {}", s.message)))
            }
            k => Err(self.fail(format!("it sent a frame of unknown kind {k:#04x}"))),
        }
    }

    fn call(&mut self, req: Req) -> Result<Resp> {
        self.send(req)?;
        self.recv()
    }

    fn check(&self) -> Result<()> {
        match &self.broken {
            Some(why) => Err(unavailable(why)),
            None => Ok(()),
        }
    }

    /// Marks the link broken; the error says which worker and why.
    fn fail(&mut self, why: String) -> Error {
        let why = format!("the worker process serving unix:{} is unreachable: {why}", self.path.display());
        let e = unavailable(&why);
        self.broken = Some(why);
        e
    }
}

fn unavailable(message: &str) -> Error {
    Error::Remote { code: Code::Unavailable, message: message.to_string() }
}

fn unexpected(what: &str, got: &Resp) -> Error {
    Error::InvalidArgument(format!("the worker answered a {what} request with {got:?}"))
}

macro_rules! expect {
    ($resp:expr, $variant:ident, $what:literal) => {
        match $resp {
            Resp::$variant(r) => r,
            other => return Err(unexpected($what, &other)),
        }
    };
}

/// One instance in a worker process (see the module docs).
pub struct SubprocessEnv {
    // A RefCell so that `get_state(&self)` can make its call; an env is used by one thread.
    link: RefCell<Link>,
    spec: EnvSpec,
    supports_state: bool,
    under_way: Option<UnderWay>,
    closed: bool,
    on_close: Option<Box<dyn FnOnce(bool) + Send>>,
}

impl SubprocessEnv {
    /// Opens one instance (made with `render_mode`) on the worker serving the framed path at
    /// the Unix socket `path`. `spec` and `supports_state` are the served env's, which the
    /// caller knows already; `max_message_bytes` bounds the replies.
    pub fn connect(
        path: &Path,
        spec: EnvSpec,
        supports_state: bool,
        render_mode: Option<&str>,
        max_message_bytes: usize,
    ) -> Result<SubprocessEnv> {
        let stream = UnixStream::connect(path).map_err(|e| {
            unavailable(&format!("cannot connect to the worker process serving unix:{}: {e}", path.display()))
        })?;
        let writer = stream.try_clone().map_err(|e| Error::Env(format!("cannot clone a socket handle: {e}")))?;
        let mut link = Link {
            reader: BufReader::with_capacity(64 << 10, stream),
            writer,
            path: path.to_path_buf(),
            buf: Vec::new(),
            scratch: Vec::new(),
            max: max_message_bytes,
            next_id: 1,
            broken: None,
        };
        let open = pb::OpenRequest {
            env_id: String::new(),
            num_envs: 1,
            autoreset_mode: pb::AutoresetMode::Disabled as i32,
            render_mode: render_mode.unwrap_or_default().to_string(),
        };
        expect!(link.call(Req::Open(open))?, Open, "open");
        Ok(SubprocessEnv {
            link: RefCell::new(link),
            spec,
            supports_state,
            under_way: None,
            closed: false,
            on_close: None,
        })
    }

    /// Calls `f` once the instance is closed, with whether the connection is still sound: a
    /// pool of workers takes the worker back for another instance then, or retires it.
    pub fn on_close(mut self, f: impl FnOnce(bool) + Send + 'static) -> SubprocessEnv {
        self.on_close = Some(Box::new(f));
        self
    }

    /// Whether the connection failed (the worker exited or misbehaved): the worker should not
    /// host another instance.
    pub fn is_broken(&self) -> bool {
        self.link.borrow().broken.is_some()
    }

    fn idle(&self) -> Result<()> {
        match self.under_way {
            None => Ok(()),
            Some(u) => Err(Error::FailedPrecondition(format!(
                "{}: a {u:?} is under way on this instance; wait for it first",
                self.spec.id
            ))),
        }
    }

    fn call(&mut self, req: Req) -> Result<Resp> {
        self.idle()?;
        self.link.get_mut().call(req)
    }

    fn start(&mut self, req: Req, what: UnderWay) -> Result<()> {
        self.idle()?;
        self.link.get_mut().send(req)?;
        self.under_way = Some(what);
        Ok(())
    }

    fn finish(&mut self, what: UnderWay) -> Result<Resp> {
        if self.under_way != Some(what) {
            return Err(Error::FailedPrecondition(format!("{}: no {what:?} is under way", self.spec.id)));
        }
        self.under_way = None;
        self.link.get_mut().recv()
    }
}

fn reset_request(seed: Option<u64>, options: &Dict) -> Req {
    Req::Reset(pb::ResetRequest { index: 0, seed, options: Some(dict_to_pb(options.clone())), wide_seed: Vec::new() })
}

fn reset_from_pb(r: pb::ResetResponse) -> Result<(Value, Dict)> {
    Ok((convert::required_value(r.observation, "reset observation")?, convert::opt_dict_from_pb(r.info)?))
}

impl Env for SubprocessEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, options: &Dict) -> Result<(Value, Dict)> {
        reset_from_pb(expect!(self.call(reset_request(seed, options))?, Reset, "reset"))
    }

    fn reset_wide_seed(&mut self, seed: &[u8], options: &Dict) -> Result<(Value, Dict)> {
        let req = pb::ResetRequest {
            index: 0,
            seed: None,
            options: Some(dict_to_pb(options.clone())),
            wide_seed: seed.to_vec(),
        };
        reset_from_pb(expect!(self.call(Req::Reset(req))?, Reset, "reset"))
    }

    fn step(&mut self, action: &Value) -> Result<Step> {
        step_from_pb(expect!(self.call(step_request(0, action))?, Step, "step"))
    }

    fn step_async(&mut self, action: &Value) -> Result<Option<Step>> {
        self.start(step_request(0, action), UnderWay::Step).map(|()| None)
    }

    fn step_wait(&mut self) -> Result<Step> {
        step_from_pb(expect!(self.finish(UnderWay::Step)?, Step, "step"))
    }

    fn reset_async(&mut self, seed: Option<u64>, options: &Dict) -> Result<Option<(Value, Dict)>> {
        self.start(reset_request(seed, options), UnderWay::Reset).map(|()| None)
    }

    fn reset_wait(&mut self) -> Result<(Value, Dict)> {
        reset_from_pb(expect!(self.finish(UnderWay::Reset)?, Reset, "reset"))
    }

    fn render(&mut self) -> Result<Tensor> {
        let r = expect!(self.call(Req::Render(pb::RenderRequest { index: 0 }))?, Render, "render");
        convert::tensor_from_pb(r.frame.ok_or_else(|| Error::InvalidArgument("render reply has no frame".into()))?)
    }

    fn get_state(&self) -> Result<Vec<u8>> {
        self.idle()?;
        let r = self.link.borrow_mut().call(Req::GetState(pb::GetStateRequest { index: 0 }))?;
        Ok(expect!(r, GetState, "get_state").state)
    }

    fn set_state(&mut self, state: &[u8]) -> Result<()> {
        let req = Req::SetState(pb::SetStateRequest { index: 0, state: state.to_vec() });
        expect!(self.call(req)?, SetState, "set_state");
        Ok(())
    }

    fn supports_state(&self) -> bool {
        self.supports_state
    }

    fn rollout_native(
        &mut self,
        ctrl: &LinearGaussianController,
        spec: &RolloutSpec,
        horizon: usize,
    ) -> Option<Result<Trajectory>> {
        // The worker runs the whole rollout: one round trip, not one a step.
        let req = rollout_request(horizon, Some(ctrl), &[(spec.clone(), None)]);
        Some((|| {
            let r = expect!(self.call(Req::Rollout(req))?, Rollout, "rollout");
            let t = r.trajectories.into_iter().next().ok_or_else(|| {
                Error::InvalidArgument("the worker answered a rollout request with no trajectory".into())
            })?;
            convert::trajectory_from_pb(t, ctrl.dx(), ctrl.du())
        })())
    }

    fn attr(&mut self, request: Attr<'_>) -> Result<Value> {
        let mut req = pb::EnvAttrRequest { index: 0, name: request.name().to_string(), ..Default::default() };
        match request {
            Attr::Call { args, kwargs, .. } => {
                req.op = pb::AttrOp::Call as i32;
                req.args = Some(pb::TupleValue { items: args.iter().cloned().map(value_to_pb).collect(), list: false });
                req.kwargs = Some(dict_to_pb(kwargs.clone()));
            }
            Attr::Get { .. } => req.op = pb::AttrOp::Get as i32,
            Attr::Set { value, .. } => {
                req.op = pb::AttrOp::Set as i32;
                req.value = Some(value_to_pb(value.clone()));
            }
        }
        let r = expect!(self.call(Req::Attr(req))?, Attr, "attr");
        convert::required_value(r.value, "attr value")
    }

    fn close(&mut self) {
        if std::mem::replace(&mut self.closed, true) {
            return;
        }
        let link = self.link.get_mut();
        // A reply still owed comes first; then the close, best effort (the worker closes the
        // instance when the connection ends anyway).
        if self.under_way.take().is_some() {
            let _ = link.recv();
        }
        let closed = link.call(Req::Close(pb::CloseRequest {}));
        if let Some(f) = self.on_close.take() {
            f(closed.is_ok() && link.broken.is_none());
        }
    }
}

impl Drop for SubprocessEnv {
    fn drop(&mut self) {
        self.close();
    }
}
