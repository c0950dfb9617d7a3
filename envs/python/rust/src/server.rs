//! The Rust service around a Python env: `gymwire-serve`'s gRPC port, its framed fast path, and
//! the calls the Python zenoh worker answers its queries with.
//!
//! One [`Service`] is one set of sessions and limits, whichever transport a request came by, as
//! in `gymwire serve`. It owns a tokio runtime; env calls run on its threads and attach to the
//! interpreter for as long as the env call lasts.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use gymwire_bridge::framed::{self, Endpoint, FramedServer};
use gymwire_bridge::{ServerConfig, ServerTls, Token};
use gymwire_proto::validate::ActionBounds;
use gymwire_proto::{Error, Registry};

use crate::env::{PyFactory, SharedFactory};
use crate::stream::transport_error;

/// The env's sessions behind every transport of one server.
#[pyclass(module = "gymwire._core", frozen)]
pub(crate) struct Service {
    service: gymwire_bridge::Service,
    runtime: Arc<OwnedRuntime>,
    id: String,
}

/// A running gRPC server (and its framed listeners) for a [`Service`].
#[pyclass(module = "gymwire._core", frozen)]
pub(crate) struct Server {
    runtime: Arc<OwnedRuntime>,
    service: gymwire_bridge::Service,
    stop: Mutex<Option<tokio::sync::oneshot::Sender<()>>>,
    task: Mutex<Option<tokio::task::JoinHandle<Result<(), String>>>>,
    framed: Mutex<Vec<FramedServer>>,
    port: u16,
    address: String,
    endpoints: Vec<String>,
}

/// A runtime that may be dropped on any thread: Python collects the objects holding it where
/// it likes, a runtime's own worker included (a collection during an env call), where a plain
/// drop would panic.
pub(crate) struct OwnedRuntime(Option<tokio::runtime::Runtime>);

impl std::ops::Deref for OwnedRuntime {
    type Target = tokio::runtime::Runtime;
    fn deref(&self) -> &tokio::runtime::Runtime {
        self.0.as_ref().expect("the runtime lives until drop")
    }
}

impl Drop for OwnedRuntime {
    fn drop(&mut self) {
        if let Some(rt) = self.0.take() {
            rt.shutdown_background();
        }
    }
}

/// Gives this runtime thread a Python thread state that it keeps for its whole life.
///
/// Every env call attaches the calling thread to the interpreter. A thread without a thread
/// state of its own gets one made by `PyGILState_Ensure` and destroyed by the matching release,
/// which costs about 17 µs a step here (a Reacher rollout ran at 0.50× in-process throughput
/// with it, 0.72× without). With a state kept, attaching only takes the GIL.
///
/// The state is never released: a thread calling back into an interpreter that is finalizing
/// (a server collected at exit) would be ended by CPython in the middle of Rust code. A thread
/// that exits leaves its state to the interpreter, which clears it at finalization.
fn keep_thread_state() {
    // SAFETY: this runs on a new runtime thread of a loaded extension module, so the interpreter
    // is initialized, and this thread holds neither the GIL nor a thread state. `Ensure` makes
    // the state and takes the GIL; `SaveThread` releases the GIL and returns the state, which
    // stays this thread's: later `PyGILState_Ensure` calls (PyO3's attach) find it and only take
    // the GIL. The `Ensure` is never matched by a release, on purpose (see above).
    #[allow(unsafe_code)]
    unsafe {
        let _state = pyo3::ffi::PyGILState_Ensure();
        let _tstate = pyo3::ffi::PyEval_SaveThread();
    }
}

fn secs(s: f64, what: &str) -> PyResult<Duration> {
    Duration::try_from_secs_f64(s)
        .map_err(|_| PyValueError::new_err(format!("{what} = {s}: expected a non-negative number of seconds")))
}

#[pymethods]
impl Service {
    /// A service for the env `factory` makes, with the server's limits, policies and security.
    #[new]
    #[pyo3(signature = (factory, *, num_envs = 1, max_num_envs = 256, action_bounds = "reject",
                        max_message_bytes = 64 << 20, max_sessions = 64, session_idle_timeout = 600.0,
                        tls_cert = None, tls_key = None, tls_client_ca = None, token = None, insecure = false,
                        threads = 2))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        factory: Py<PyFactory>,
        num_envs: u32,
        max_num_envs: u32,
        action_bounds: &str,
        max_message_bytes: usize,
        max_sessions: usize,
        session_idle_timeout: f64,
        tls_cert: Option<Vec<u8>>,
        tls_key: Option<Vec<u8>>,
        tls_client_ca: Option<Vec<u8>>,
        token: Option<String>,
        insecure: bool,
        threads: usize,
    ) -> PyResult<Service> {
        let bounds = match action_bounds {
            "reject" => ActionBounds::Reject,
            "clip" => ActionBounds::Clip,
            other => {
                return Err(PyValueError::new_err(format!("action_bounds {other:?}: expected \"reject\" or \"clip\"")));
            }
        };
        let tls = match (tls_cert, tls_key) {
            (Some(cert_pem), Some(key_pem)) => Some(ServerTls { cert_pem, key_pem, client_ca_pem: tls_client_ca }),
            (None, None) if tls_client_ca.is_none() => None,
            _ => {
                return Err(PyValueError::new_err(
                    "TLS needs both tls_cert and tls_key (tls_client_ca needs both too)",
                ));
            }
        };
        let token = token.map(|t| Token::new(&t)).transpose().map_err(|e| PyValueError::new_err(e.to_string()))?;
        let mut config = ServerConfig::default()
            .with_action_bounds(bounds)
            .with_max_message_bytes(max_message_bytes)
            .with_max_sessions(max_sessions);
        config.max_num_envs = max_num_envs;
        config = config.with_num_envs(num_envs);
        config.session_idle_timeout = secs(session_idle_timeout, "session_idle_timeout")?;
        config.tls = tls;
        config.token = token;
        config.insecure = insecure;
        let id = factory.get().spec_id().to_string();
        let mut registry = Registry::new();
        registry.register(Arc::new(SharedFactory(factory)));
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(threads.max(1))
            .thread_name("gymwire-serve")
            .on_thread_start(keep_thread_state)
            // Blocking threads (block_in_place hands a worker's env call to one) live long, so
            // that few thread states are made (see keep_thread_state).
            .thread_keep_alive(Duration::from_secs(3600))
            .enable_all()
            .build()
            .map_err(|e| PyOSError::new_err(format!("cannot start the server's runtime: {e}")))?;
        Ok(Service {
            service: gymwire_bridge::Service::new(registry, config),
            runtime: Arc::new(OwnedRuntime(Some(runtime))),
            id,
        })
    }

    /// The served env id.
    #[getter]
    fn id(&self) -> &str {
        &self.id
    }

    /// Serves gRPC on `listen` (`HOST:PORT`; port 0 picks one; `None`: no gRPC port, as a
    /// worker process has) and the framed path on each of `framed` (`tcp://HOST:PORT`,
    /// `tls://HOST:PORT`, `unix:PATH`). Returns at once.
    #[pyo3(signature = (listen, framed = Vec::new()))]
    fn serve(&self, py: Python<'_>, listen: Option<&str>, framed: Vec<String>) -> PyResult<Server> {
        let addr: Option<std::net::SocketAddr> = listen
            .map(|l| {
                l.parse().map_err(|_| {
                    PyValueError::new_err(format!("listen address {l:?}: expected HOST:PORT, e.g. 127.0.0.1:0"))
                })
            })
            .transpose()?;
        let endpoints = framed
            .iter()
            .map(|f| Endpoint::parse(f))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        let service = self.service.clone();
        let config = service.config().clone();
        if let Some(addr) = addr {
            gymwire_bridge::auth::check_listen(addr, config.tls.is_some(), config.insecure)
                .map_err(|e| PyValueError::new_err(e.to_string()))?;
        }
        if let Some(tls) = &config.tls {
            tls.check().map_err(|e| {
                PyOSError::new_err(format!("cannot serve TLS: {e}; is the key the one the certificate was issued for?"))
            })?;
        }
        let runtime = self.runtime.clone();
        py.detach(|| {
            runtime.block_on(async {
                let listener = match addr {
                    Some(addr) => Some(
                        tokio::net::TcpListener::bind(addr)
                            .await
                            .map_err(|e| PyOSError::new_err(format!("cannot listen on {addr}: {e}")))?,
                    ),
                    None => None,
                };
                let bound = listener
                    .as_ref()
                    .map(|l| l.local_addr())
                    .transpose()
                    .map_err(|e| PyOSError::new_err(e.to_string()))?;
                let mut framed_servers: Vec<FramedServer> = Vec::new();
                for ep in &endpoints {
                    match framed::spawn(service.clone(), ep).await {
                        Ok(s) => framed_servers.push(s),
                        Err(e) => {
                            // Nothing stays listening from a server that did not start.
                            for s in framed_servers {
                                s.shutdown().await;
                            }
                            return Err(PyOSError::new_err(e.to_string()));
                        }
                    }
                }
                let names = framed_servers.iter().map(|s| s.endpoint().to_string()).collect();
                let (tx, rx) = tokio::sync::oneshot::channel::<()>();
                let task = listener.map(|listener| {
                    let svc = service.clone();
                    tokio::spawn(async move {
                        gymwire_bridge::grpc_server::serve_service(svc, listener, async move {
                            let _ = rx.await;
                        })
                        .await
                        .map_err(|e| e.to_string())
                    })
                });
                let scheme = if config.tls.is_some() { "grpcs" } else { "grpc" };
                Ok(Server {
                    runtime: runtime.clone(),
                    service,
                    stop: Mutex::new(Some(tx)),
                    task: Mutex::new(task),
                    framed: Mutex::new(framed_servers),
                    port: bound.map_or(0, |b| b.port()),
                    address: bound.map_or_else(String::new, |b| format!("{scheme}://{b}")),
                    endpoints: names,
                })
            })
        })
    }

    /// Answers one zenoh query: `op` is `handshake`, `open`, `call` or `close`, `payload` the
    /// encoded request; `env_id` fills an empty one. Raises `TransportError(code, message)`.
    fn answer<'py>(&self, py: Python<'py>, op: &str, env_id: &str, payload: &[u8]) -> PyResult<Bound<'py, PyBytes>> {
        let limit = self.service.config().max_message_bytes;
        if payload.len() > limit {
            return Err(transport_error(Error::ResourceExhausted(format!(
                "the {op} request is {} bytes; this server accepts at most {limit}",
                payload.len()
            ))));
        }
        let out = py.detach(|| {
            self.runtime.block_on(gymwire_bridge::zenoh_transport::worker::answer(
                &self.service,
                op,
                env_id.to_string(),
                payload,
            ))
        });
        let out = out.map_err(transport_error)?;
        if out.len() > limit {
            return Err(transport_error(Error::ResourceExhausted(format!(
                "the {op} reply is {} bytes, over this server's limit of {limit}",
                out.len()
            ))));
        }
        Ok(PyBytes::new(py, &out))
    }

    /// Open session streams end with UNAVAILABLE from now on; new ones are refused.
    fn begin_shutdown(&self) {
        self.service.begin_shutdown();
    }

    /// Sessions open now (streams and unary).
    #[getter]
    fn open_sessions(&self) -> usize {
        self.service.open_sessions()
    }
}

#[pymethods]
impl Server {
    /// The bound gRPC port.
    #[getter]
    fn port(&self) -> u16 {
        self.port
    }

    /// `grpc://HOST:PORT` (or `grpcs://`).
    #[getter]
    fn address(&self) -> &str {
        &self.address
    }

    /// The framed endpoints, bound (a port 0 replaced by the real one).
    #[getter]
    fn framed(&self) -> Vec<String> {
        self.endpoints.clone()
    }

    /// Stops: the framed listeners close, open session streams end with UNAVAILABLE (calls in
    /// flight finish, within the service's 5 s shutdown grace), and this waits at most `grace`
    /// seconds (plus one) for the gRPC server to finish. Idempotent.
    #[pyo3(signature = (grace = 5.0))]
    fn stop(&self, py: Python<'_>, grace: f64) -> PyResult<()> {
        let grace = secs(grace, "grace")?;
        let tx = self.stop.lock().ok().and_then(|mut g| g.take());
        let task = self.task.lock().ok().and_then(|mut g| g.take());
        let framed = self.framed.lock().map(|mut g| std::mem::take(&mut *g)).unwrap_or_default();
        self.service.begin_shutdown();
        let result = py.detach(|| {
            self.runtime.block_on(async {
                if let Some(tx) = tx {
                    let _ = tx.send(());
                }
                for f in framed {
                    f.shutdown().await;
                }
                match task {
                    Some(t) => match tokio::time::timeout(grace + Duration::from_secs(1), t).await {
                        Ok(Ok(r)) => r,
                        Ok(Err(e)) => Err(e.to_string()),
                        Err(_) => Ok(()),
                    },
                    None => Ok(()),
                }
            })
        });
        result.map_err(PyOSError::new_err)
    }

    /// Blocks until the server stops or `timeout` seconds pass; whether it stopped. Signals
    /// reach Python between calls, so a main loop calls this with a short timeout.
    #[pyo3(signature = (timeout = None))]
    fn wait(&self, py: Python<'_>, timeout: Option<f64>) -> PyResult<bool> {
        let deadline = timeout.map(|t| secs(t, "timeout")).transpose()?;
        let finished = |s: &Server| s.task.lock().map(|g| g.as_ref().is_none_or(|t| t.is_finished())).unwrap_or(true);
        let start = std::time::Instant::now();
        Ok(py.detach(|| {
            loop {
                if finished(self) {
                    return true;
                }
                if deadline.is_some_and(|d| start.elapsed() >= d) {
                    return false;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }))
    }
}
