//! Links the system's AV1 decoder, libdav1d (ABI 6: dav1d 1.x). On Linux the versioned name
//! is linked verbatim, so the runtime package alone (Debian's `libdav1d6`) is enough to build;
//! elsewhere `-ldav1d`.

fn main() {
    let target_os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    if target_os == "linux" {
        println!("cargo:rustc-link-lib=dylib:+verbatim=libdav1d.so.6");
    } else {
        println!("cargo:rustc-link-lib=dylib=dav1d");
    }
}
