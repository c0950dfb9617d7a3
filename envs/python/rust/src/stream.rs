//! The client's session stream: a [`Stream`] takes a serialized
//! `gymwire.v1.SessionRequest` and returns the serialized `SessionResponse`, over a gRPC
//! session stream (`grpc://`, `grpcs://`, tonic) or the framed path (`tcp://`, `tls://`,
//! `unix:`). The GIL is released while the request is on the wire.

use std::sync::Mutex;
use std::time::Duration;

use prost::Message;
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyList, PyTuple};
use tokio::sync::mpsc;

use gymwire_bridge::framed::{self, FramedLink};
use gymwire_bridge::{Address, Client, ClientConfig, ClientTls, Token};
use gymwire_proto::convert::{self, value_to_pb};
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};
use gymwire_proto::space::Space;
use gymwire_proto::{Code, Error};

use crate::convert::{detail, dict_to_py, space_from_py, value_from_py, value_to_py, value_to_py_in};

create_exception!(_core, TransportError, PyException, "A failed call: `args` are (grpc status code, message).");
create_exception!(
    _core,
    RemoteError,
    PyException,
    "An error reply (the session goes on): `args` are (grpc status code, message)."
);

enum Link {
    /// The stream opens with the first request: a server may send its response headers only
    /// with its first reply (grpcio's Python server does), so nothing can be awaited before.
    Grpc {
        client: Box<Client>,
        open: Option<(mpsc::Sender<pb::SessionRequest>, tonic::Streaming<pb::SessionResponse>)>,
    },
    Framed(Box<FramedLink>),
}

/// One session stream to a gymwire server.
#[pyclass(module = "gymwire._core")]
pub(crate) struct Stream {
    /// The link and the runtime that drives it (one worker keeps the HTTP/2 connection
    /// serviced between calls); `None` once closed.
    state: Mutex<Option<(tokio::runtime::Runtime, Link)>>,
    timeout: Duration,
    spin: Duration,
    next_id: std::sync::atomic::AtomicU64,
    observation_space: Mutex<Option<Space>>,
}

impl Drop for Stream {
    fn drop(&mut self) {
        // Python may collect a stream on any thread, a server runtime's own included (a
        // collection that runs during an env call), where dropping a runtime would panic.
        if let Some((rt, link)) = self.state.get_mut().ok().and_then(Option::take) {
            drop(link);
            rt.shutdown_background();
        }
    }
}

/// A status with the errors under it: a transport failure says what happened only there, and
/// is UNAVAILABLE (tonic reports it as UNKNOWN).
fn status_error(s: tonic::Status) -> Error {
    match std::error::Error::source(&s) {
        // An HTTP/2 protocol error is the connection failing (a plaintext client talking to a
        // TLS server sees one), not the server's INTERNAL error.
        _ if s.code() == tonic::Code::Internal && s.message().starts_with("h2 protocol error") => {
            Error::Remote { code: Code::Unavailable, message: s.message().to_string() }
        }
        Some(src) if s.code() == tonic::Code::Unknown => Error::Remote {
            code: Code::Unavailable,
            message: format!("{}: {}", s.message(), gymwire_bridge::grpc_client::error_chain(src)),
        },
        _ => Error::Remote { code: Code::from_i32(s.code() as i32), message: s.message().to_string() },
    }
}

pub(crate) fn transport_error(e: Error) -> PyErr {
    TransportError::new_err((e.code() as i32, e.message()))
}

fn unavailable(message: impl Into<String>) -> Error {
    Error::Remote { code: Code::Unavailable, message: message.into() }
}

impl Stream {
    /// One request and its reply, the GIL released by the caller. The request's id is this
    /// stream's next; a transport failure closes the stream.
    fn round_trip(&self, mut req: pb::SessionRequest) -> Result<pb::SessionResponse, Error> {
        req.id = self.next_id.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let (timeout, spin) = (self.timeout, self.spin);
        let mut guard = self.state.lock().map_err(|_| unavailable("the stream's lock is poisoned"))?;
        let (runtime, link) = guard.as_mut().ok_or_else(|| unavailable("the session stream is closed"))?;
        let r = runtime.block_on(async {
            match link {
                Link::Grpc { client, open } => {
                    let inbound = match open {
                        Some((tx, inbound)) => {
                            tx.send(req).await.map_err(|_| unavailable("the server closed the session stream"))?;
                            inbound
                        }
                        None => {
                            let (tx, rx) = mpsc::channel(4);
                            tx.send(req).await.map_err(|_| unavailable("the session stream is closed"))?;
                            let mut raw = client.raw();
                            let call = raw.session(tokio_stream::wrappers::ReceiverStream::new(rx));
                            let inbound = match tokio::time::timeout(timeout, call).await {
                                Err(_) => {
                                    return Err(Error::Remote {
                                        code: Code::DeadlineExceeded,
                                        message: format!("the session stream did not open within {timeout:?}"),
                                    });
                                }
                                Ok(r) => r.map_err(status_error)?.into_inner(),
                            };
                            &mut open.insert((tx, inbound)).1
                        }
                    };
                    // Polled without parking for a while first, as the framed link does:
                    // the reply then costs one thread wake-up (the runtime's, on the
                    // socket), not two.
                    match tokio::time::timeout(timeout, framed::poll_briefly(inbound.message(), spin)).await {
                        Err(_) => Err(Error::Remote {
                            code: Code::DeadlineExceeded,
                            message: format!("no reply within {timeout:?}"),
                        }),
                        Ok(Err(s)) => Err(status_error(s)),
                        Ok(Ok(None)) => Err(unavailable("the server closed the session stream")),
                        Ok(Ok(Some(r))) => Ok(r),
                    }
                }
                Link::Framed(l) => {
                    l.send(&req).await?;
                    l.flush().await?;
                    match tokio::time::timeout(timeout, l.recv()).await {
                        Err(_) => Err(Error::Remote {
                            code: Code::DeadlineExceeded,
                            message: format!("no reply within {timeout:?}"),
                        }),
                        Ok(r) => r,
                    }
                }
            }
        });
        if r.is_err() {
            // A broken stream cannot carry another request.
            if let Some((rt, link)) = guard.take() {
                drop(link);
                rt.shutdown_background();
            }
        }
        r
    }

    /// A typed call: the GIL released on the wire; an error reply raises `RemoteError`.
    fn call(&self, py: Python<'_>, kind: Req) -> PyResult<Resp> {
        let req = pb::SessionRequest { id: 0, kind: Some(kind) };
        let resp = py.detach(|| self.round_trip(req)).map_err(transport_error)?;
        match resp.kind {
            Some(Resp::Error(s)) => Err(RemoteError::new_err((s.code, s.message))),
            Some(k) => Ok(k),
            None => Err(remote_error(Error::InvalidArgument("the reply has no result".into()))),
        }
    }

    /// An observation decoded in the observation space, as a local env returns it.
    fn observation<'py>(&self, py: Python<'py>, v: Option<pb::Value>) -> PyResult<Bound<'py, PyAny>> {
        let v = convert::required_value(v, "observation").map_err(remote_error)?;
        let guard =
            self.observation_space.lock().map_err(|_| transport_error(unavailable("the stream's lock is poisoned")))?;
        match guard.as_ref() {
            Some(space) => value_to_py_in(py, space, &v),
            None => value_to_py(py, &v),
        }
    }
}

fn info_to_py<'py>(py: Python<'py>, d: Option<pb::Dict>) -> PyResult<Bound<'py, PyAny>> {
    let d = convert::opt_dict_from_pb(d).map_err(remote_error)?;
    Ok(dict_to_py(py, &d)?.into_any())
}

fn pybool(py: Python<'_>, b: bool) -> Bound<'_, PyAny> {
    pyo3::types::PyBool::new(py, b).to_owned().into_any()
}

fn unexpected(what: &str, got: &Resp) -> PyErr {
    remote_error(Error::InvalidArgument(format!("the server answered a {what} request with {got:?}")))
}

/// An error reply (or an undecodable one) as `RemoteError(code, message)`: the session goes on.
fn remote_error(e: Error) -> PyErr {
    RemoteError::new_err((e.code() as i32, e.message()))
}

#[pymethods]
impl Stream {
    /// Connects to `address`. `ca`, `cert`, `key` are PEM bytes (for `grpcs://` and `tls://`),
    /// `token` the bearer token; timeouts in seconds.
    #[new]
    #[pyo3(signature = (address, *, max_message_bytes = 64 << 20, ca = None, cert = None, key = None,
                        server_name = None, token = None, timeout = 60.0, connect_timeout = 10.0,
                        reply_spin = 250e-6))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        address: &str,
        max_message_bytes: usize,
        ca: Option<Vec<u8>>,
        cert: Option<Vec<u8>>,
        key: Option<Vec<u8>>,
        server_name: Option<String>,
        token: Option<String>,
        timeout: f64,
        connect_timeout: f64,
        reply_spin: f64,
    ) -> PyResult<Stream> {
        let secs = |s: f64, what: &str| {
            Duration::try_from_secs_f64(s).map_err(|_| {
                pyo3::exceptions::PyValueError::new_err(format!(
                    "{what} = {s}: expected a non-negative number of seconds"
                ))
            })
        };
        let token = token
            .map(|t| Token::new(&t))
            .transpose()
            .map_err(|e| transport_error(Error::InvalidArgument(e.to_string())))?;
        let config = ClientConfig {
            timeout: secs(timeout, "timeout")?,
            connect_timeout: secs(connect_timeout, "connect_timeout")?,
            max_message_bytes,
            tls: ca.map(|ca_pem| ClientTls { ca_pem, identity: cert.zip(key), server_name }),
            token,
            // The calling thread waits for each reply without parking for this long: a reply
            // within it then costs one thread wake-up (the runtime's, on the socket) instead of
            // two. 250 µs covers a loopback step of the envs benchmarked (docs/bench.md); a
            // longer call parks after it, having spent that much CPU.
            reply_spin: secs(reply_spin, "reply_spin")?,
            ..ClientConfig::default()
        };
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("gymwire-python")
            .enable_all()
            .build()
            .map_err(|e| transport_error(unavailable(e.to_string())))?;
        let address = address.to_string();
        let (timeout, spin) = (config.timeout, config.reply_spin);
        let link = py.detach(|| {
            runtime.block_on(async {
                let bad = |e: gymwire_bridge::BridgeError| match e {
                    gymwire_bridge::BridgeError::Protocol(p) => p,
                    gymwire_bridge::BridgeError::Address { .. } => Error::InvalidArgument(e.to_string()),
                    other => unavailable(other.to_string()),
                };
                match Address::parse(&address).map_err(bad)? {
                    a @ Address::Grpc { .. } => {
                        let client = Client::connect(&a.to_string(), config).await.map_err(bad)?;
                        Ok::<_, Error>(Link::Grpc { client: Box::new(client), open: None })
                    }
                    Address::Framed { endpoint } => {
                        let link = FramedLink::connect(&endpoint, &config).await.map_err(bad)?;
                        Ok(Link::Framed(Box::new(link.with_reply_spin(config.reply_spin))))
                    }
                    other => Err(Error::InvalidArgument(format!(
                        "{other}: the Python client speaks grpc://, grpcs://, tcp://, tls:// and unix:; \
                         reach zenoh workers through `gymwire bridge --from zenoh:… --listen HOST:PORT`"
                    ))),
                }
            })
        });
        let link = link.map_err(transport_error)?;
        Ok(Stream {
            state: Mutex::new(Some((runtime, link))),
            timeout,
            spin,
            next_id: std::sync::atomic::AtomicU64::new(1),
            observation_space: Mutex::new(None),
        })
    }

    /// Sends one serialized `SessionRequest`; returns the serialized `SessionResponse` (errors
    /// of the call travel in band in it; a broken stream raises `TransportError`).
    fn send<'py>(&self, py: Python<'py>, request: &[u8]) -> PyResult<Bound<'py, PyBytes>> {
        let req = pb::SessionRequest::decode(request).map_err(|e| {
            transport_error(Error::InvalidArgument(format!("the request does not decode as a SessionRequest: {e}")))
        })?;
        let reply = py.detach(|| self.round_trip(req)).map_err(transport_error)?;
        Ok(PyBytes::new(py, &reply.encode_to_vec()))
    }

    /// The space that [`Stream::step`] and [`Stream::step_batch`] decode observations in: the
    /// env's, or a vector env's batched one.
    fn set_observation_space(&self, space: &Bound<'_, PyAny>) -> PyResult<()> {
        let space = space_from_py(space).map_err(|e| pyo3::exceptions::PyValueError::new_err(detail(&e)))?;
        *self.observation_space.lock().map_err(|_| transport_error(unavailable("the stream's lock is poisoned")))? =
            Some(space);
        Ok(())
    }

    /// `env.step(action)` on instance `index`, converted here: `action` as
    /// `gymwire.codec.to_action` made it; returns `(observation, reward, terminated, truncated,
    /// info)` as a local env returns them. An error reply raises `RemoteError`.
    fn step<'py>(&self, py: Python<'py>, index: u32, action: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyTuple>> {
        let action = value_from_py(action).map_err(|e| remote_error(Error::InvalidArgument(detail(&e))))?;
        let req = Req::Step(pb::StepRequest { index, action: Some(value_to_pb(action)) });
        let r = match self.call(py, req)? {
            Resp::Step(r) => r,
            other => return Err(unexpected("step", &other)),
        };
        let obs = self.observation(py, r.observation)?;
        let info = info_to_py(py, r.info)?;
        PyTuple::new(
            py,
            [obs, r.reward.into_pyobject(py)?.into_any(), pybool(py, r.terminated), pybool(py, r.truncated), info],
        )
    }

    /// `VectorEnv.step(actions)`, converted here: returns `(observations, rewards, terminated,
    /// truncated, infos)` with NumPy arrays for the middle three and one dict per instance.
    fn step_batch<'py>(&self, py: Python<'py>, actions: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyTuple>> {
        let actions = value_from_py(actions).map_err(|e| remote_error(Error::InvalidArgument(detail(&e))))?;
        let req = Req::StepBatch(pb::StepBatchRequest { actions: Some(value_to_pb(actions)) });
        let r = match self.call(py, req)? {
            Resp::StepBatch(r) => r,
            other => return Err(unexpected("step_batch", &other)),
        };
        let obs = self.observation(py, r.observations)?;
        let infos = r.infos.into_iter().map(|d| info_to_py(py, Some(d))).collect::<PyResult<Vec<_>>>()?;
        PyTuple::new(
            py,
            [
                obs,
                numpy::PyArray1::from_vec(py, r.rewards).into_any(),
                numpy::PyArray1::from_vec(py, r.terminated).into_any(),
                numpy::PyArray1::from_vec(py, r.truncated).into_any(),
                PyList::new(py, infos)?.into_any(),
            ],
        )
    }

    /// Ends the stream and its connection (the server closes the session's envs).
    fn close(&self, py: Python<'_>) {
        let taken = self.state.lock().ok().and_then(|mut g| g.take());
        if let Some((rt, link)) = taken {
            py.detach(|| {
                drop(link);
                // The connection's tasks go with the runtime, so the server sees it close now.
                rt.shutdown_background();
            });
        }
    }

    /// Whether the stream is closed (by `close` or a transport failure).
    #[getter]
    fn closed(&self) -> bool {
        self.state.lock().map(|g| g.is_none()).unwrap_or(true)
    }
}
