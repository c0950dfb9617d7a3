//! `gymwire._core`: the Rust core under the Python package.
//!
//! - [`stream`]: the client's session stream (`RemoteEnv`, `RemoteVectorEnv`) over gRPC or the
//!   framed path;
//! - [`env`]: a Python Gymnasium env behind the core's `Env` trait;
//! - [`server`]: the Rust service, its gRPC server and framed listeners around that env, and
//!   the calls the Python zenoh worker answers with;
//! - [`convert`]: Python objects ⟷ values and spaces.

mod convert;
mod env;
mod server;
mod stream;

use pyo3::prelude::*;

/// The module.
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<stream::Stream>()?;
    m.add_class::<env::PyFactory>()?;
    m.add_class::<server::Service>()?;
    m.add_class::<server::Server>()?;
    m.add("TransportError", m.py().get_type::<stream::TransportError>())?;
    m.add("RemoteError", m.py().get_type::<stream::RemoteError>())?;
    Ok(())
}
