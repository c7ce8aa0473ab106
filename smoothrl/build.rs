//! Embeds libtorch's library folder as an rpath, so `smoothrl` and the test binaries find
//! `libtorch_cpu.so` without `LD_LIBRARY_PATH`.

fn main() {
    // torch-sys declares `links = "torch"`-style metadata and exports its lib dir to crates
    // that depend on it directly.
    if let Ok(lib_dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib_dir}");
    }
}
