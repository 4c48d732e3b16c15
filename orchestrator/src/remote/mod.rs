//! A run that takes actors from other hosts: `up --listen ENDPOINT` generates the run's TLS
//! material and the credentials file a joining host needs into `<run dir>/remote/` (owner-only),
//! and starts the network bridge ([`transport::net::Listener`]). A resumed run keeps its
//! credentials, so joined hosts can come back with the file they have. [`join`] is the other
//! hosts' side.
//!
//! Owns the run dir's remote/ files and the host names; how bytes cross hosts is transport's.

pub mod join;

use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

use anyhow::Context;
use protocol::run_dir::RunDir;
use transport::net::{Credentials, Endpoint, Listener, Tls};

/// This host's name as `actors_per_host` shows it: letters, digits, `.`, `-` and `_`.
pub fn hostname() -> String {
    let name = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    let name = name.trim();
    if valid_host(name) {
        name.to_string()
    } else {
        "localhost".to_string()
    }
}

/// A host label: 1–64 letters, digits, `.`, `-` or `_` (it goes into metrics.csv).
pub fn valid_host(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_'))
}

/// Writes `text` to `path` readable by its owner alone, atomically.
fn write_private(path: &Path, text: &str) -> anyhow::Result<()> {
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(&tmp)
        .with_context(|| format!("creating {}", tmp.display()))?;
    f.write_all(text.as_bytes())
        .and_then(|_| f.sync_all())
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming into {}", path.display()))
}

/// A resumed run's credentials, kept so that joined hosts can come back with the file they
/// have: `None` when there are none (a new run) or they are for the other protocol (`tls`
/// says which is wanted; then new ones are made); else the listener's TLS material (`None`
/// over plain TCP). Files that are there but cannot be read, or are not this run's, are an
/// error: new credentials would lock every joined host out without a word.
fn existing_credentials(
    run_dir: &Path,
    run: &str,
    token: &str,
    tls: bool,
) -> anyhow::Result<Option<Option<Tls>>> {
    let files = RunDir::new(run_dir);
    let fix = |path: &Path, why: String| {
        anyhow::anyhow!(
            "{}: {why}; restore it, or delete {} to make new credentials (joined hosts then need the new credentials.toml)",
            path.display(),
            files.remote().display()
        )
    };
    let path = files.credentials();
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(fix(&path, format!("cannot be read ({e})"))),
    };
    let c = Credentials::from_toml(&text).map_err(|e| fix(&path, e))?;
    if c.run != run || !protocol::token::matches(&c.token, token) {
        return Err(fix(
            &path,
            format!("holds run '{}'s credentials, not this run's", c.run),
        ));
    }
    if c.tls.is_some() != tls {
        return Ok(None);
    }
    if !tls {
        return Ok(Some(None));
    }
    let path = files.listener();
    let text =
        std::fs::read_to_string(&path).map_err(|e| fix(&path, format!("cannot be read ({e})")))?;
    let listener: Tls = toml::from_str(&text).map_err(|e: toml::de::Error| {
        fix(
            &path,
            format!("is not the listener's TLS material ({})", e.message()),
        )
    })?;
    Ok(Some(Some(listener)))
}

/// Makes sure the run dir holds this run's credentials (a resumed run's, kept: see
/// [`existing_credentials`]; else new ones, written there); returns the listener's TLS material.
fn prepare_credentials(
    run_dir: &Path,
    run: &str,
    token: &str,
    tls: bool,
) -> anyhow::Result<Option<Tls>> {
    let dir = RunDir::new(run_dir).remote();
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(&dir)
        .with_context(|| format!("creating {}", dir.display()))?;
    if let Some(listener) = existing_credentials(run_dir, run, token, tls)? {
        return Ok(listener);
    }
    let (listener, joiner) = if tls {
        let (l, j) = transport::net::generate_tls(run).map_err(anyhow::Error::msg)?;
        (Some(l), Some(j))
    } else {
        (None, None)
    };
    let c = Credentials {
        run: run.to_string(),
        token: token.to_string(),
        tls: joiner,
    };
    if let Some(l) = &listener {
        write_private(&RunDir::new(run_dir).listener(), &toml::to_string(l)?)?;
    }
    write_private(&RunDir::new(run_dir).credentials(), &c.to_toml())?;
    Ok(listener)
}

/// What [`listen`] needs, checked before the run writes or starts anything: the endpoint's
/// address can be listened on here, and a resumed run's credentials are whole.
pub fn check_listen(plan: &crate::run::RunPlan, endpoint: &Endpoint) -> anyhow::Result<()> {
    let addr = endpoint.address();
    std::net::TcpListener::bind(addr).map_err(|e| {
        anyhow::anyhow!(
            "--listen {endpoint}: cannot listen on {addr} ({e}); is another process using the port? Choose another port, or an address of this host"
        )
    })?;
    if plan.resume {
        existing_credentials(&plan.run_dir, &plan.run, &plan.token, endpoint.is_tls())?;
    }
    Ok(())
}

/// Starts listening for other hosts' actors of `plan`'s run; prints what they need.
pub fn listen(plan: &crate::run::RunPlan, endpoint: &Endpoint) -> anyhow::Result<Listener> {
    let (run_dir, run, token) = (plan.run_dir.as_path(), plan.run.as_str(), &plan.token);
    let tls = prepare_credentials(run_dir, run, token, endpoint.is_tls())?;
    let mut listener = Listener::start(run, endpoint, tls.as_ref(), plan.config.lease_s)
        .with_context(|| format!("listening on {endpoint}"))?;
    serve_task(&mut listener, run_dir, token)?;
    println!(
        "listening on {endpoint} ({}); other hosts join with:\n  orchestrator join --connect {} --run {run} --credentials FILE --actors K --index-base {}\n  with FILE a copy of {} (owner-only: it holds the run token{})",
        if endpoint.is_tls() {
            "mutual TLS, the run's own CA"
        } else {
            "plain TCP: for trusted networks only"
        },
        connect_hint(endpoint),
        plan.actors,
        RunDir::new(run_dir).credentials().display(),
        if endpoint.is_tls() {
            " and a TLS key"
        } else {
            ""
        }
    );
    Ok(listener)
}

/// A task file's bundle goes to joining hosts over the link, so they need only the binaries and
/// the credentials; a built-in task is in every binary already.
fn serve_task(listener: &mut Listener, run_dir: &Path, token: &str) -> anyhow::Result<()> {
    let files = RunDir::new(run_dir);
    let Ok(text) = std::fs::read_to_string(files.task_manifest()) else {
        return Ok(());
    };
    let manifest =
        protocol::task_bundle::TaskManifest::from_json(&text).map_err(anyhow::Error::msg)?;
    if manifest.builtin {
        return Ok(());
    }
    let bytes = protocol::task_bundle::pack(&files.task(), manifest).map_err(anyhow::Error::msg)?;
    listener.serve_task(token.to_string(), bytes)?;
    Ok(())
}

/// `tls/0.0.0.0:7447` → `tls/HOST:7447` (the address others connect to).
fn connect_hint(endpoint: &Endpoint) -> String {
    let text = endpoint.to_string();
    let (proto, addr) = text.split_once('/').unwrap_or(("tls", &text));
    let port = addr.rsplit_once(':').map_or("7447", |(_, p)| p);
    let host = addr.rsplit_once(':').map_or("", |(h, _)| h);
    if matches!(host, "0.0.0.0" | "[::]" | "") {
        format!("{proto}/{}:{port}", hostname())
    } else {
        text.clone()
    }
}

/// `sh -c THEN` as another host of this machine sees it, for the tests and `bench --remote`:
/// `unshare` into fresh mount and PID namespaces (root only) with private /dev/shm and /tmp, so no
/// iceoryx2 service, process or run dir of this host is visible. `bins`, the model files and the
/// MuJoCo library this build uses stay at their own paths (even under /tmp), and `credentials`
/// is written to /tmp/credentials.toml inside (owner-only) before THEN runs. The namespace and
/// all in it are killed when the returned command's process dies.
pub fn other_host(bins: &Path, credentials: &str, then: &str) -> std::process::Command {
    let mut keep: Vec<PathBuf> = vec![bins.to_path_buf(), actor::task::assets_dir(None)];
    keep.extend(mujoco_library_dir());
    let keep: Vec<PathBuf> = keep
        .iter()
        .filter_map(|p| std::fs::canonicalize(p).ok())
        .collect();
    let mut outer: Vec<&PathBuf> = Vec::new();
    for p in &keep {
        if !keep.iter().any(|q| q != p && p.starts_with(q)) && !outer.contains(&p) {
            outer.push(p);
        }
    }
    let quote = |p: &Path| format!("'{}'", p.display().to_string().replace('\'', r"'\''"));
    let mut script = String::from("set -e\nmount -t tmpfs tmpfs /dev/shm\n");
    for (i, p) in outer.iter().enumerate() {
        script += &format!(
            "mkdir /dev/shm/.keep{i}; mount --bind {} /dev/shm/.keep{i}\n",
            quote(p)
        );
    }
    script += "mount -t tmpfs tmpfs /tmp\n";
    for (i, p) in outer.iter().enumerate() {
        script += &format!(
            "mkdir -p {p}; mount --bind /dev/shm/.keep{i} {p}; umount /dev/shm/.keep{i}; rmdir /dev/shm/.keep{i}\n",
            p = quote(p)
        );
    }
    script += "set +e\numask 077; printf '%s' \"$CREDS\" > /tmp/credentials.toml\n";
    let mut cmd = std::process::Command::new("unshare");
    cmd.args([
        "--mount",
        "--pid",
        "--fork",
        "--mount-proc",
        "--kill-child=SIGKILL",
    ])
    .args(["sh", "-c", &(script + then)])
    .env("CREDS", credentials);
    cmd
}

/// The folder of the libmujoco the binaries were linked against (their rpath; .cargo/config.toml
/// sets it for every build).
fn mujoco_library_dir() -> Option<PathBuf> {
    option_env!("MUJOCO_DYNAMIC_LINK_DIR").map(PathBuf::from)
}
