//! Build script of `uspc-export`: compiles `proto/tensorboard/` with protox (pure Rust, no
//! system `protoc`) into prost messages.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=../../proto/tensorboard");
    let fds = protox::compile(["tensorboard/event.proto"], ["../../proto"])?;
    prost_build::Config::new().compile_fds(fds)?;
    Ok(())
}
