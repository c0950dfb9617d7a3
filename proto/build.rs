//! Compiles `gymwire/v1/*.proto` with protox (pure Rust; no system protoc) and generates the
//! prost messages and the tonic service with tonic-prost-build; the same for dm_env_rpc v1.

use std::path::PathBuf;

const PROTOS: &[&str] = &[
    "gymwire/v1/tensor.proto",
    "gymwire/v1/space.proto",
    "gymwire/v1/env.proto",
    "gymwire/v1/rollout.proto",
    "gymwire/v1/service.proto",
    "gymwire/v1/robot.proto",
];

/// DeepMind's dm_env_rpc v1, which gymwire servers also answer (a translation of the service).
const DM_ENV_RPC: &[&str] = &["dm_env_rpc/v1/dm_env_rpc.proto", "google/rpc/status.proto"];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    for p in PROTOS.iter().chain(DM_ENV_RPC) {
        println!("cargo:rerun-if-changed={p}");
    }
    let fds = protox::compile(PROTOS, ["."])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    // The encoded descriptor set is embedded so tests can check it decodes and clients can
    // offer reflection later.
    std::fs::write(out.join("gymwire_v1_descriptor.bin"), prost::Message::encode_to_vec(&fds))?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        // The channel constructor lives in gymwire-bridge; this crate opens no sockets.
        .build_transport(false)
        .compile_fds(fds)?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .build_transport(false)
        .compile_fds(protox::compile(DM_ENV_RPC, ["."])?)?;
    Ok(())
}
