//! Embeds an rpath to libtorch's `lib/` so that the binary and the tests run
//! without `LD_LIBRARY_PATH` (the path comes from `.cargo/config.toml`).
fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    if let Ok(libtorch) = std::env::var("LIBTORCH") {
        let lib = std::path::Path::new(&libtorch).join("lib");
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    }
}
