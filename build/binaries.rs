//! Build script shared by the packages whose binaries ship (actor, orchestrator, learner) and the
//! integration tests. Two facts only a build knows:
//! - the rpath to libmujoco.so (mujoco-rs adds none): the build tree's, from .cargo/config.toml;
//!   `make dist` rewrites it to `$ORIGIN/../lib` in the release's copies;
//! - the commit the binaries were built from (`PPO_COMMIT`, for `--version`): `$PPO_COMMIT` when
//!   set, else git's HEAD, else "unknown" (a source tree without .git).
use std::path::Path;
use std::process::Command;

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
    println!("cargo::rerun-if-env-changed=PPO_COMMIT");
    let commit = std::env::var("PPO_COMMIT")
        .ok()
        .filter(|c| !c.is_empty())
        .or_else(git_head)
        .unwrap_or_else(|| "unknown".to_string());
    println!("cargo::rustc-env=PPO_COMMIT={commit}");
}

/// HEAD's short hash; reruns when HEAD moves (a commit, a checkout).
fn git_head() -> Option<String> {
    let out = Command::new("git")
        .args([
            "rev-parse",
            "--absolute-git-dir",
            "--symbolic-full-name",
            "HEAD",
        ])
        .output()
        .ok()?;
    let text = String::from_utf8(out.stdout).ok()?;
    let mut lines = text.lines();
    let git_dir = Path::new(lines.next()?);
    // A path that does not exist would rerun this script on every build.
    let watch = |path: &Path| {
        if path.exists() {
            println!("cargo::rerun-if-changed={}", path.display());
        }
    };
    watch(&git_dir.join("HEAD"));
    if let Some(reference) = lines.next().filter(|r| r.starts_with("refs/")) {
        watch(&git_dir.join(reference));
        watch(&git_dir.join("packed-refs"));
    }
    let out = Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .output()
        .ok()?;
    let hash = String::from_utf8(out.stdout).ok()?.trim().to_string();
    (out.status.success() && !hash.is_empty()).then_some(hash)
}
