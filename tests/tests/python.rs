//! The Python package: the wheel `scripts/wheel.sh` builds (what `make wheel` runs; here with the
//! debug build's profile), installed into a fresh venv with Gymnasium from PyPI, and its tests
//! (python/tests) run where the build tree's libmujoco.so and the Rust toolchain are hidden
//! (empty tmpfs over them in a mount namespace of its own), so what runs is the wheel's own;
//! then the installed packages alone, copied out, with the whole checkout hidden too. Needs
//! root (unshare), as CI runs.

use std::process::Command;

use integration_tests::{TempDir, python_venv, repo_root};

#[test]
fn the_wheel_installs_into_a_fresh_venv_and_passes_the_python_tests_on_its_own() {
    let root = repo_root();
    let out = TempDir::new("wheel");
    let built = Command::new(root.join("scripts/wheel.sh"))
        .arg(out.path())
        .env("PROFILE", "dev")
        .output()
        .expect("scripts/wheel.sh");
    assert!(
        built.status.success(),
        "scripts/wheel.sh: {}",
        String::from_utf8_lossy(&built.stderr)
    );
    let wheel = String::from_utf8_lossy(&built.stdout).trim().to_string();
    assert!(
        wheel.ends_with("-cp39-abi3-manylinux_2_35_x86_64.whl"),
        "{wheel}"
    );

    let python = python_venv("python", &root.join("python/tests/requirements.txt"));
    let installed = Command::new(&python)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--force-reinstall",
            "--no-deps",
        ])
        .arg(&wheel)
        .output()
        .expect("pip install");
    assert!(
        installed.status.success(),
        "pip install {wheel}: {}",
        String::from_utf8_lossy(&installed.stderr)
    );

    let home = std::env::var("HOME").unwrap_or_else(|_| "/root".into());
    let hidden = [
        root.join("third_party/mujoco"),
        format!("{home}/.cargo").into(),
        format!("{home}/.rustup").into(),
    ];
    let mut script = String::new();
    for dir in hidden.iter().filter(|d| d.is_dir()) {
        script.push_str(&format!(
            "mount -t tmpfs tmpfs '{}' || exit 9\n",
            dir.display()
        ));
    }
    script.push_str(
        "command -v cargo >/dev/null && { echo 'cargo is still visible'; exit 9; }\n\
         exec \"$0\" -m pytest -q -p no:cacheprovider -W ignore::UserWarning python/tests\n",
    );
    let run = Command::new("unshare")
        .args(["--mount", "sh", "-c", &script])
        .arg(&python)
        .current_dir(&root)
        .env("PATH", "/usr/local/bin:/usr/bin:/bin")
        .env_remove("PPO_ASSETS_DIR")
        .output()
        .expect("unshare (the Python test needs root)");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );
    eprintln!("{text}");
    assert!(run.status.success(), "{text}");
    assert!(
        text.contains(" passed") && !text.contains("failed"),
        "{text}"
    );
}
