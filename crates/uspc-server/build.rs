//! Build script of `uspc-server`.
//!
//! - Compiles `proto/` with protox (pure Rust, so no system `protoc`) and generates the tonic
//!   server and client, plus the encoded descriptor set the reflection service serves.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=../../proto");
    let mut compiler = protox::Compiler::new(["../../proto"])?;
    compiler
        .include_source_info(true)
        .include_imports(true)
        .open_file("uspc/v1/uspc.proto")?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("uspc_descriptor.bin"),
        compiler.encode_file_descriptor_set(),
    )?;
    tonic_prost_build::configure()
        .skip_protoc_run()
        // Undecodable requests are INVALID_ARGUMENT, not INTERNAL (crates/uspc-server/src/codec.rs).
        .codec_path("crate::codec::StrictCodec")
        .compile_fds(compiler.file_descriptor_set())?;
    Ok(())
}
