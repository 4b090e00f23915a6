//! Compiles proto/ with protox (pure Rust), so building needs no protoc.
//! The same descriptor set feeds the generated code and server reflection.

use std::path::PathBuf;

use prost::Message;

const PROTOS: &[&str] =
    &["floorloc/v1/common.proto", "floorloc/v1/floorplan_service.proto", "floorloc/v1/localization_service.proto"];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto");
    let fds = protox::compile(PROTOS, ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("floorloc_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure().build_client(true).build_server(true).compile_fds(fds)?;
    Ok(())
}
