//! Compiles `proto/` with a pure-Rust protobuf compiler (protox), so the
//! build needs no system `protoc`, then generates the prost messages and
//! tonic client and server. The encoded descriptor set is kept in OUT_DIR
//! for gRPC server reflection.

use std::path::PathBuf;

use protox::prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "proto/eapshape/v1/eapshape.proto";
    println!("cargo:rerun-if-changed={proto}");
    let descriptors = protox::compile([proto], ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("eapshape_descriptor.bin"),
        descriptors.encode_to_vec(),
    )?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .compile_fds(descriptors)?;
    Ok(())
}
