//! Generates the client from the repository's own proto/ with protox (pure
//! Rust), as the server's build.rs does, so the load generator always speaks
//! the API being tested and building it needs no protoc.

const PROTOS: &[&str] =
    &["floorloc/v1/common.proto", "floorloc/v1/floorplan_service.proto", "floorloc/v1/localization_service.proto"];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=../proto");
    let fds = protox::compile(PROTOS, ["../proto"])?;
    tonic_prost_build::configure().build_client(true).build_server(false).compile_fds(fds)?;
    Ok(())
}
