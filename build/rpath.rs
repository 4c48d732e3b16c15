//! Build script shared by every package that links MuJoCo: mujoco-rs adds no rpath, so without this
//! binaries and test executables would need LD_LIBRARY_PATH to find libmujoco.so.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
