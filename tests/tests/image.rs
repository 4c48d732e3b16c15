//! The OCI image (`scripts/image.sh`, what `make image` runs) from scratch with buildah, and its
//! root filesystem run as a container runtime would: chrooted in fresh mount, PID and network
//! namespaces, with a fresh /proc, a /dev of a few device nodes, an in-memory /dev/shm and /tmp,
//! and nothing else of the host. (`podman run` cannot run here: crun refuses this machine's
//! hybrid cgroups; docs/DEPLOY.md says so.) There it trains a short run with the image's
//! entrypoint. Needs root and buildah; the image and its container are removed.

use std::path::Path;
use std::process::Command;

use integration_tests::{TempDir, exit_and_output, release_tarball, repo_root};

fn run(program: &str, args: &[&str]) -> String {
    let out = Command::new(program)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{program}: {e} (the image test needs buildah)"));
    assert!(
        out.status.success(),
        "{program} {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

/// The image and its working container, removed on drop.
struct Image {
    tag: String,
    container: Option<String>,
}

impl Drop for Image {
    fn drop(&mut self) {
        if let Some(c) = &self.container {
            let _ = Command::new("buildah").args(["umount", c]).output();
            let _ = Command::new("buildah").args(["rm", c]).output();
        }
        let _ = Command::new("buildah")
            .args(["rmi", "-f", &self.tag])
            .output();
    }
}

/// `sh -c` of `script` with the root filesystem `root` set up as a runtime would, then
/// `chroot root ENTRYPOINT ARGS` (the image's entrypoint and the arguments).
fn in_container(root: &Path, entrypoint: &str, args: &str) -> (i32, String) {
    let script = format!(
        "set -e\nm='{root}'\nip link set lo up\n\
         mount -t proc proc $m/proc\nmount -t tmpfs tmpfs $m/dev\n\
         mkdir $m/dev/shm\nmount -t tmpfs -o size=256m tmpfs $m/dev/shm\n\
         for n in null zero urandom random; do touch $m/dev/$n; mount --bind /dev/$n $m/dev/$n; done\n\
         mount -t tmpfs tmpfs $m/tmp\nset +e\n\
         chroot $m {entrypoint} {args}\n",
        root = root.display()
    );
    let out = orchestrator::remote::in_namespaces(&script, true)
        .output()
        .expect("unshare");
    exit_and_output(&out)
}

#[test]
fn the_image_from_scratch_trains_with_nothing_of_the_host() {
    let tmp = TempDir::new("image");
    let tarball = release_tarball(tmp.path());
    let tag = format!("localhost/ppo-iox-test:{}", std::process::id());
    let mut image = Image {
        tag: tag.clone(),
        container: None,
    };
    let built = Command::new(repo_root().join("scripts/image.sh"))
        .arg("--tarball")
        .arg(&tarball)
        .args(["--tag", &tag])
        .output()
        .expect("scripts/image.sh");
    assert!(
        built.status.success(),
        "scripts/image.sh: {}",
        String::from_utf8_lossy(&built.stderr)
    );
    let entrypoint = run(
        "buildah",
        &["inspect", "--format", "{{.OCIv1.Config.Entrypoint}}", &tag],
    );
    assert_eq!(entrypoint, "[/opt/ppo-iox/bin/orchestrator]");
    let workdir = run(
        "buildah",
        &["inspect", "--format", "{{.OCIv1.Config.WorkingDir}}", &tag],
    );
    let container = run("buildah", &["from", &tag]);
    image.container = Some(container.clone());
    let root = std::path::PathBuf::from(run("buildah", &["mount", &container]));
    // Nothing but the release, the C library and a few files of /etc.
    let top: Vec<String> = std::fs::read_dir(&root)
        .expect("rootfs")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        !root.join("bin/sh").exists() && !root.join("usr").exists(),
        "{top:?}"
    );
    let (code, out) = in_container(&root, "/opt/ppo-iox/bin/orchestrator", "--version");
    assert_eq!(code, 0, "{out}");
    assert!(out.starts_with("orchestrator "), "{out}");
    // A run as `podman run IMAGE up …` starts it, its run dir in the image's working directory.
    let args = format!(
        "up --actors 2 --task Hopper --total-steps 2048 --run-dir {workdir}/runs/img \
         --set rollout_len=1024 --set chunk_len=256 --set batch_size=256"
    );
    let (code, out) = in_container(&root, "/opt/ppo-iox/bin/orchestrator", &args);
    assert_eq!(code, 0, "{out}");
    let run = root.join(workdir.trim_start_matches('/')).join("runs/img");
    let rows = std::fs::read_to_string(run.join(protocol::run_dir::METRICS)).expect("metrics");
    assert_eq!(rows.lines().count(), 3, "{rows}");
    assert!(
        std::fs::read_to_string(run.join(protocol::run_dir::SUMMARY))
            .expect("summary")
            .contains("\"completed\": true")
    );
}
