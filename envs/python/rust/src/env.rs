//! A Python Gymnasium env behind the core's [`Env`] trait, so the Rust service (its sessions,
//! validation, batching, rollouts) serves it.
//!
//! Every call attaches to the interpreter for the env call and the conversions only; the
//! server's threads wait for the GIL like any Python thread. What the env itself raises is an
//! env failure: its traceback goes to the server's stderr, its type and message into the
//! status. A `gymwire.errors.GymwireError` raised by env code (a task refusing its reset
//! options) keeps its own status code.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use pyo3::intern;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyTuple};

use gymwire_bridge::SubprocessEnv;
use gymwire_proto::{Attr, Dict, Env, EnvFactory, EnvSpec, Error, Result, Step, Tensor, Value};

use crate::convert::{
    array_to_tensor, detail, dict_from_py, dict_to_py, space_from_py, value_from_py, value_to_py, value_to_py_in,
};

/// The status for an exception raised by the env during `what`.
pub(crate) fn env_error(py: Python<'_>, e: PyErr, what: &str) -> Error {
    let value = e.value(py);
    let own = py
        .import("gymwire.errors")
        .and_then(|m| m.getattr("GymwireError"))
        .is_ok_and(|base| value.is_instance(&base).unwrap_or(false));
    if own {
        let code = value.getattr("code").ok().and_then(|c| {
            c.extract::<i32>().ok().or_else(|| c.getattr("value").and_then(|v| v.get_item(0)?.extract::<i32>()).ok())
        });
        return Error::remote(code.unwrap_or(2), value.str().map(|s| s.to_string()).unwrap_or_default());
    }
    // The env's own failure: the server's log gets the traceback, the client the gist.
    e.display(py);
    let kind = value.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "Exception".into());
    let message = value.str().map(|s| s.to_string()).unwrap_or_default();
    Error::Env(format!("{what} raised {kind}: {message}"))
}

/// An env's reply that does not follow Gymnasium's API.
fn bad_reply(id: &str, what: &str, e: impl std::fmt::Display) -> Error {
    Error::Env(format!("{id}: {what} {e}"))
}

/// One instance of a Python env (as `gymnasium.make` made it, with its wrappers).
pub(crate) struct PyEnv {
    env: Py<PyAny>,
    spec: EnvSpec,
    supports_state: bool,
    closed: bool,
}

impl PyEnv {
    /// `env.reset(seed=seed, options=options)` with `seed` a Python int or `None`.
    fn reset_with(&mut self, py: Python<'_>, seed: Bound<'_, PyAny>, options: &Dict) -> Result<(Value, Dict)> {
        let kwargs = PyDict::new(py);
        let set = |k: &str, v: Bound<'_, PyAny>| kwargs.set_item(k, v).map_err(|e| Error::Env(e.to_string()));
        set("seed", seed)?;
        if !options.is_empty() {
            set("options", dict_to_py(py, options).map_err(|e| Error::Env(e.to_string()))?.into_any())?;
        }
        let out = self.call(py, intern!(py, "reset"), (), Some(&kwargs))?;
        let id = &self.spec.id;
        let (obs, info) = out
            .extract::<(Bound<'_, PyAny>, Bound<'_, PyAny>)>()
            .map_err(|_| bad_reply(id, "reset returned", format!("{out}; expected (observation, info)")))?;
        let obs = value_from_py(&obs).map_err(|e| bad_reply(id, "reset's observation:", detail(&e)))?;
        let info = dict_from_py(&info).map_err(|e| bad_reply(id, "reset's info:", detail(&e)))?;
        Ok((obs, info))
    }

    fn call<'py>(
        &self,
        py: Python<'py>,
        method: &Bound<'py, pyo3::types::PyString>,
        args: impl pyo3::call::PyCallArgs<'py>,
        kwargs: Option<&Bound<'py, PyDict>>,
    ) -> Result<Bound<'py, PyAny>> {
        self.env
            .bind(py)
            .call_method(method, args, kwargs)
            .map_err(|e| env_error(py, e, &format!("{}.{}", self.spec.id, method)))
    }
}

impl Env for PyEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, options: &Dict) -> Result<(Value, Dict)> {
        Python::attach(|py| {
            let seed = seed.into_pyobject(py).map_err(|e| Error::Env(e.to_string()))?.into_any();
            self.reset_with(py, seed, options)
        })
    }

    fn reset_wide_seed(&mut self, seed: &[u8], options: &Dict) -> Result<(Value, Dict)> {
        Python::attach(|py| {
            // A Python int of any size, as Gymnasium takes it.
            let seed = py
                .get_type::<pyo3::types::PyInt>()
                .call_method1(intern!(py, "from_bytes"), (PyBytes::new(py, seed), "little"))
                .map_err(|e| Error::Env(e.to_string()))?;
            self.reset_with(py, seed, options)
        })
    }

    fn step(&mut self, action: &Value) -> Result<Step> {
        Python::attach(|py| {
            let a = value_to_py_in(py, &self.spec.action_space, action).map_err(|e| Error::Env(e.to_string()))?;
            let out = self.call(py, intern!(py, "step"), (a,), None)?;
            let id = &self.spec.id;
            let t = out.cast::<PyTuple>().ok().filter(|t| t.len() == 5).ok_or_else(|| {
                bad_reply(
                    id,
                    "step returned",
                    format!("{out}; expected (observation, reward, terminated, truncated, info)"),
                )
            })?;
            let item = |i| t.get_item(i).map_err(|e| Error::Env(e.to_string()));
            let observation = value_from_py(&item(0)?).map_err(|e| bad_reply(id, "step's observation:", detail(&e)))?;
            let reward = item(1)?.extract::<f64>().map_err(|e| bad_reply(id, "step's reward:", e))?;
            let terminated = item(2)?.is_truthy().map_err(|e| bad_reply(id, "step's terminated:", e))?;
            let truncated = item(3)?.is_truthy().map_err(|e| bad_reply(id, "step's truncated:", e))?;
            let info = dict_from_py(&item(4)?).map_err(|e| bad_reply(id, "step's info:", detail(&e)))?;
            Ok(Step { observation, reward, terminated, truncated, info })
        })
    }

    fn render(&mut self) -> Result<Tensor> {
        Python::attach(|py| {
            let frame = self.call(py, intern!(py, "render"), (), None)?;
            let id = &self.spec.id;
            let a = frame.cast::<numpy::PyUntypedArray>().map_err(|_| {
                Error::Unsupported(format!(
                    "{id}.render() returned {}, not an array",
                    frame.get_type().name().map(|n| n.to_string()).unwrap_or_default()
                ))
            })?;
            array_to_tensor(a).map_err(|e| bad_reply(id, "render's frame:", detail(&e)))
        })
    }

    fn get_state(&self) -> Result<Vec<u8>> {
        if !self.supports_state {
            return Err(Error::Unsupported(format!("get_state needs a MuJoCo env; {} is not one", self.spec.id)));
        }
        Python::attach(|py| {
            let what = format!("{}: get_state", self.spec.id);
            let state = py
                .import("gymwire.adapter")
                .and_then(|m| m.call_method1("get_state", (self.env.bind(py),)))
                .map_err(|e| env_error(py, e, &what))?;
            let bytes = state.cast::<PyBytes>().map_err(|e| Error::Env(format!("{what}: {e}")))?;
            Ok(bytes.as_bytes().to_vec())
        })
    }

    fn set_state(&mut self, state: &[u8]) -> Result<()> {
        if !self.supports_state {
            return Err(Error::Unsupported(format!("set_state needs a MuJoCo env; {} is not one", self.spec.id)));
        }
        Python::attach(|py| {
            let what = format!("{}: set_state", self.spec.id);
            py.import("gymwire.adapter")
                .and_then(|m| m.call_method1("set_state", (self.env.bind(py), PyBytes::new(py, state))))
                .map(|_| ())
                .map_err(|e| env_error(py, e, &what))
        })
    }

    fn supports_state(&self) -> bool {
        self.supports_state
    }

    fn runs_in_parallel(&self) -> bool {
        // Every call holds the GIL: instances on parallel threads only contend for it.
        false
    }

    fn attr(&mut self, request: Attr<'_>) -> Result<Value> {
        Python::attach(|py| {
            let env = self.env.bind(py);
            let id = &self.spec.id;
            let name = request.name();
            let missing = |e: PyErr| {
                if e.is_instance_of::<pyo3::exceptions::PyAttributeError>(py) {
                    Error::NotFound(format!("{id} has no attribute {name:?}"))
                } else {
                    env_error(py, e, &format!("{id}: getattr({name:?})"))
                }
            };
            let conv = |e: PyErr| Error::InvalidArgument(format!("{id}.{name}: {e}"));
            // Through the wrappers, as Gymnasium's vector envs look names up (Gymnasium 1.x
            // wrappers do not forward attributes themselves).
            let get = |name: &str| env.call_method1(intern!(py, "get_wrapper_attr"), (name,));
            let out = match request {
                Attr::Get { name } => get(name).map_err(missing)?,
                Attr::Call { name, args, kwargs } => {
                    let f = get(name).map_err(missing)?;
                    if f.is_callable() {
                        let args =
                            args.iter().map(|a| value_to_py(py, a)).collect::<PyResult<Vec<_>>>().map_err(conv)?;
                        let args = PyTuple::new(py, args).map_err(conv)?;
                        let kwargs = dict_to_py(py, kwargs).map_err(conv)?;
                        f.call(args, Some(&kwargs)).map_err(|e| env_error(py, e, &format!("{id}.{name}")))?
                    } else {
                        f
                    }
                }
                Attr::Set { name, value } => {
                    let v = value_to_py(py, value).map_err(conv)?;
                    env.call_method1(intern!(py, "set_wrapper_attr"), (name, v))
                        .map_err(|e| env_error(py, e, &format!("{id}: set_wrapper_attr({name:?})")))?;
                    return Ok(Value::None);
                }
            };
            value_from_py(&out)
                .map_err(|e| Error::Env(format!("{id}.{name} returned a value the wire cannot carry: {}", detail(&e))))
        })
    }

    fn rollout_native(
        &mut self,
        ctrl: &gymwire_proto::controller::LinearGaussianController,
        spec: &gymwire_proto::rollout::RolloutSpec,
        horizon: usize,
    ) -> Option<Result<gymwire_proto::rollout::Trajectory>> {
        // The core's stepped rollout, with the interpreter held for all of it: each step's
        // attach is then a count, not a GIL hand-off, and instances rolled out on parallel
        // threads overlap where the env itself lets the GIL go (MuJoCo while it steps).
        Some(Python::attach(|_| gymwire_proto::rollout::rollout(&mut Stepped(self), ctrl, spec, horizon)))
    }

    fn close(&mut self) {
        if std::mem::replace(&mut self.closed, true) {
            return;
        }
        Python::attach(|py| {
            if let Err(e) = self.env.bind(py).call_method0(intern!(py, "close")) {
                // Closing must not fail the session; the log says what happened.
                eprintln!("gymwire: closing {} failed:", self.spec.id);
                e.display(py);
            }
        });
    }
}

/// A [`PyEnv`] stepped by the core's rollout (it has no rollout of its own, so the rollout does
/// not come back to [`PyEnv::rollout_native`]).
struct Stepped<'a>(&'a mut PyEnv);

impl Env for Stepped<'_> {
    fn spec(&self) -> &EnvSpec {
        self.0.spec()
    }
    fn reset(&mut self, seed: Option<u64>, options: &Dict) -> Result<(Value, Dict)> {
        self.0.reset(seed, options)
    }
    fn step(&mut self, action: &Value) -> Result<Step> {
        self.0.step(action)
    }
}

impl Drop for PyEnv {
    fn drop(&mut self) {
        self.close();
    }
}

/// Makes instances of one Python env: `make(render_mode)` returns a new `gymnasium.Env`.
#[pyclass(module = "gymwire._core", name = "EnvFactory", frozen)]
pub(crate) struct PyFactory {
    make: Py<PyAny>,
    spec: EnvSpec,
    supports_state: bool,
    /// Where instances live when not in this process.
    workers: Option<Workers>,
}

/// Worker processes that host a factory's instances, one each (`gymwire.workers.WorkerPool`):
/// idle ones wait here for the next instance, and `spawn` starts another when none is idle.
struct Workers {
    spawn: Py<PyAny>,
    idle: Arc<Mutex<Vec<PathBuf>>>,
    max_message_bytes: usize,
}

fn unix_path(endpoint: &str) -> PyResult<PathBuf> {
    match endpoint.strip_prefix("unix:") {
        Some(p) if !p.is_empty() => Ok(PathBuf::from(p)),
        _ => Err(pyo3::exceptions::PyValueError::new_err(format!("worker endpoint {endpoint:?}: expected unix:PATH"))),
    }
}

#[pymethods]
impl PyFactory {
    /// `make` builds an instance from a render mode (or `None`); `probe` is one instance, from
    /// which the spaces are read; `description` holds the rest of the spec (see
    /// `gymwire.adapter.describe`).
    #[new]
    fn new(make: Py<PyAny>, probe: &Bound<'_, PyAny>, description: &Bound<'_, PyDict>) -> PyResult<PyFactory> {
        let py = probe.py();
        let invalid = |e: Error| pyo3::exceptions::PyValueError::new_err(detail(&e));
        let get = |k: &str| -> PyResult<Bound<'_, PyAny>> {
            description.get_item(k)?.ok_or_else(|| pyo3::exceptions::PyKeyError::new_err(k.to_string()))
        };
        let observation_space = space_from_py(&probe.getattr(intern!(py, "observation_space"))?).map_err(invalid)?;
        let action_space = space_from_py(&probe.getattr(intern!(py, "action_space"))?).map_err(invalid)?;
        let metadata: String = get("metadata_json")?.extract()?;
        let metadata = match serde_json::from_str(&metadata) {
            Ok(serde_json::Value::Object(m)) => m,
            _ => return Err(pyo3::exceptions::PyValueError::new_err("metadata_json is not a JSON object")),
        };
        let spec = EnvSpec {
            id: get("id")?.extract()?,
            observation_space,
            action_space,
            dt: get("dt")?.extract()?,
            max_episode_steps: get("max_episode_steps")?.extract()?,
            render_modes: get("render_modes")?.extract()?,
            render_fps: get("render_fps")?.extract()?,
            metadata,
            reward_threshold: get("reward_threshold")?.extract()?,
            nondeterministic: get("nondeterministic")?.extract()?,
        };
        Ok(PyFactory { make, spec, supports_state: get("supports_state")?.extract()?, workers: None })
    }

    /// The same env with its instances hosted by worker processes, one each: `endpoints` are
    /// the idle workers' `unix:PATH`s, `spawn()` starts one more and returns its endpoint.
    fn with_workers(
        &self,
        py: Python<'_>,
        spawn: Py<PyAny>,
        endpoints: Vec<String>,
        max_message_bytes: usize,
    ) -> PyResult<PyFactory> {
        let idle = endpoints.iter().map(|e| unix_path(e)).collect::<PyResult<Vec<_>>>()?;
        Ok(PyFactory {
            make: self.make.clone_ref(py),
            spec: self.spec.clone(),
            supports_state: self.supports_state,
            workers: Some(Workers { spawn, idle: Arc::new(Mutex::new(idle)), max_message_bytes }),
        })
    }

    /// Workers waiting for an instance (0 when instances live in this process).
    #[getter]
    fn idle_workers(&self) -> usize {
        self.workers.as_ref().map_or(0, |w| w.idle.lock().map_or(0, |g| g.len()))
    }

    /// The served id.
    #[getter]
    fn id(&self) -> &str {
        self.spec_id()
    }
}

impl PyFactory {
    /// The served id.
    pub(crate) fn spec_id(&self) -> &str {
        &self.spec.id
    }
}

impl EnvFactory for PyFactory {
    fn spec(&self) -> EnvSpec {
        self.spec.clone()
    }

    fn make(&self, render_mode: Option<&str>) -> Result<Box<dyn Env>> {
        if let Some(w) = &self.workers {
            return self.make_on_worker(w, render_mode);
        }
        Python::attach(|py| {
            let what = format!("making {}", self.spec.id);
            let env = self.make.call1(py, (render_mode,)).map_err(|e| env_error(py, e, &what))?;
            Ok(Box::new(PyEnv { env, spec: self.spec.clone(), supports_state: self.supports_state, closed: false })
                as Box<dyn Env>)
        })
    }

    fn supports_state(&self) -> bool {
        self.supports_state
    }
}

impl PyFactory {
    /// An instance on an idle worker, or on a new one when none is idle.
    fn make_on_worker(&self, w: &Workers, render_mode: Option<&str>) -> Result<Box<dyn Env>> {
        loop {
            let idle = w.idle.lock().ok().and_then(|mut g| g.pop());
            let fresh = idle.is_none();
            let path = match idle {
                Some(p) => p,
                None => Python::attach(|py| {
                    let what = format!("starting a worker process for {}", self.spec.id);
                    let endpoint = w.spawn.call0(py).map_err(|e| env_error(py, e, &what))?;
                    let endpoint: String = endpoint.extract(py).map_err(|e: PyErr| env_error(py, e, &what))?;
                    unix_path(&endpoint).map_err(|e| Error::Env(format!("{what}: {e}")))
                })?,
            };
            match SubprocessEnv::connect(
                &path,
                self.spec.clone(),
                self.supports_state,
                render_mode,
                w.max_message_bytes,
            ) {
                Ok(env) => {
                    let idle = w.idle.clone();
                    // A sound worker hosts the next instance; one whose connection failed is
                    // left to the pool, which ends it with the server.
                    return Ok(Box::new(env.on_close(move |sound| {
                        if sound && let Ok(mut g) = idle.lock() {
                            g.push(path);
                        }
                    })));
                }
                // An idle worker that has exited since: the next one, or a new one.
                Err(e) if e.code() == gymwire_proto::Code::Unavailable && !fresh => {
                    eprintln!("gymwire: skipping a worker process that is gone: {}", e.message());
                }
                Err(e) => {
                    if e.code() != gymwire_proto::Code::Unavailable
                        && let Ok(mut g) = w.idle.lock()
                    {
                        g.push(path);
                    }
                    return Err(e);
                }
            }
        }
    }
}

/// A factory shared by the registry and Python (the registry holds an `Arc<dyn EnvFactory>`).
pub(crate) struct SharedFactory(pub(crate) Py<PyFactory>);

impl EnvFactory for SharedFactory {
    fn spec(&self) -> EnvSpec {
        self.0.get().spec()
    }
    fn make(&self, render_mode: Option<&str>) -> Result<Box<dyn Env>> {
        self.0.get().make(render_mode)
    }
    fn supports_state(&self) -> bool {
        self.0.get().supports_state
    }
}
