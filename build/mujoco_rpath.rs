// Shared build script of every crate that links MuJoCo into a binary or test: puts the directory of
// libmujoco.so (MUJOCO_DYNAMIC_LINK_DIR, set by .cargo/config.toml) on the run path, so binaries and
// test executables find it without LD_LIBRARY_PATH.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    match std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        Ok(dir) => println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}"),
        Err(_) => println!("cargo::warning=MUJOCO_DYNAMIC_LINK_DIR is not set; run scripts/setup.sh (binaries will need LD_LIBRARY_PATH)"),
    }
}
