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

/// A folder's credentials: the joiners' file (run id, token, their TLS certificate) and the
/// listener's TLS material (`None` over plain TCP). A run dir's remote/, or the folder
/// `orchestrator credentials` made before the run.
#[derive(Debug, Clone, PartialEq)]
pub struct CredentialFiles {
    pub joiners: Credentials,
    pub listener: Option<Tls>,
}

/// `dir`'s credentials.toml and listener.toml; `None` when it holds no credentials.toml. A file
/// that is there but cannot be read, or does not belong with the other, is an error naming it.
fn read_credential_files(dir: &Path) -> Result<Option<CredentialFiles>, (PathBuf, String)> {
    let path = dir.join(protocol::run_dir::CREDENTIALS);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err((path, format!("cannot be read ({e})"))),
    };
    let joiners = Credentials::from_toml(&text).map_err(|e| (path.clone(), e))?;
    if !protocol::wire::valid_run_id(&joiners.run) || !protocol::token::valid(&joiners.token) {
        return Err((path, "holds no valid run id and token".to_string()));
    }
    let Some(joiner_tls) = &joiners.tls else {
        return Ok(Some(CredentialFiles {
            joiners,
            listener: None,
        }));
    };
    let path = dir.join(protocol::run_dir::LISTENER);
    let text = std::fs::read_to_string(&path)
        .map_err(|e| (path.clone(), format!("cannot be read ({e})")))?;
    let listener: Tls = toml::from_str(&text).map_err(|e: toml::de::Error| {
        (
            path.clone(),
            format!("is not the listener's TLS material ({})", e.message()),
        )
    })?;
    if listener.ca != joiner_tls.ca {
        return Err((
            path,
            format!(
                "was signed by another CA than {}: the two files are of different runs",
                protocol::run_dir::CREDENTIALS
            ),
        ));
    }
    Ok(Some(CredentialFiles {
        joiners,
        listener: Some(listener),
    }))
}

/// A resumed run's credentials, kept so that joined hosts can come back with the file they
/// have: `None` when there are none (a new run) or they are for the other protocol (`tls`
/// says which is wanted; then new ones are made). Files that are there but cannot be read, or
/// are not this run's, are an error: new credentials would lock every joined host out without a
/// word.
fn existing_credentials(
    run_dir: &Path,
    run: &str,
    token: &str,
    tls: bool,
) -> anyhow::Result<Option<CredentialFiles>> {
    let files = RunDir::new(run_dir);
    let fix = |path: &Path, why: String| {
        anyhow::anyhow!(
            "{}: {why}; restore it, or delete {} to make new credentials (joined hosts then need the new credentials.toml)",
            path.display(),
            files.remote().display()
        )
    };
    let Some(found) = read_credential_files(&files.remote()).map_err(|(p, why)| fix(&p, why))?
    else {
        return Ok(None);
    };
    let c = &found.joiners;
    if c.run != run || !protocol::token::matches(&c.token, token) {
        return Err(fix(
            &files.credentials(),
            format!("holds run '{}'s credentials, not this run's", c.run),
        ));
    }
    Ok((c.tls.is_some() == tls).then_some(found))
}

/// Reads the credentials `orchestrator credentials` made (`up --credentials DIR`), checked for
/// an endpoint that wants TLS or not: both files readable, of one run and one CA.
pub fn read_premade(dir: &Path, tls: bool) -> anyhow::Result<CredentialFiles> {
    let fix = |path: &Path, why: String| {
        anyhow::anyhow!(
            "--credentials {}: {} {why}; make them again with `orchestrator credentials --out DIR --run ID`",
            dir.display(),
            path.display()
        )
    };
    let found = read_credential_files(dir)
        .map_err(|(p, why)| fix(&p, why))?
        .ok_or_else(|| {
            let path = dir.join(protocol::run_dir::CREDENTIALS);
            fix(&path, "is missing".to_string())
        })?;
    if found.joiners.tls.is_some() != tls {
        let (made, other) = if tls { ("tcp", "tls") } else { ("tls", "tcp") };
        anyhow::bail!(
            "--credentials {}: made for a {made}/ listener, not {other}/; use --listen {made}/ADDR:PORT, or make them again (`orchestrator credentials` {})",
            dir.display(),
            if tls { "without --tcp" } else { "with --tcp" }
        );
    }
    Ok(found)
}

/// New credentials for run `run` with `token`: the run's CA, the listener's and the joiners'
/// certificates (`tls`), or the token alone (plain TCP).
fn new_credentials(run: &str, token: &str, tls: bool) -> anyhow::Result<CredentialFiles> {
    let (listener, joiner) = if tls {
        let (l, j) = transport::net::generate_tls(run).map_err(anyhow::Error::msg)?;
        (Some(l), Some(j))
    } else {
        (None, None)
    };
    let joiners = Credentials {
        run: run.to_string(),
        token: token.to_string(),
        tls: joiner,
    };
    Ok(CredentialFiles { joiners, listener })
}

/// Writes `files` into `dir` (created owner-only), each file owner-only.
fn write_credential_files(dir: &Path, files: &CredentialFiles) -> anyhow::Result<()> {
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
        .with_context(|| format!("creating {}", dir.display()))?;
    if let Some(l) = &files.listener {
        write_private(&dir.join(protocol::run_dir::LISTENER), &toml::to_string(l)?)?;
    }
    write_private(
        &dir.join(protocol::run_dir::CREDENTIALS),
        &files.joiners.to_toml(),
    )
}

/// Makes sure the run dir holds this run's credentials (a resumed run's, kept: see
/// [`existing_credentials`]; else `premade`'s or new ones, written there); returns the
/// listener's TLS material. Premade ones must equal those a resumed run kept.
fn prepare_credentials(
    plan: &crate::run::RunPlan,
    tls: bool,
    premade: Option<&CredentialFiles>,
) -> anyhow::Result<Option<Tls>> {
    if let Some(kept) = kept_credentials(plan, tls, premade)? {
        return Ok(kept.listener);
    }
    let files = match premade {
        Some(p) => p.clone(),
        None => new_credentials(&plan.run, &plan.token, tls)?,
    };
    write_credential_files(&RunDir::new(&plan.run_dir).remote(), &files)?;
    Ok(files.listener)
}

/// The credentials the run dir keeps ([`existing_credentials`]), which `premade` ones must equal.
fn kept_credentials(
    plan: &crate::run::RunPlan,
    tls: bool,
    premade: Option<&CredentialFiles>,
) -> anyhow::Result<Option<CredentialFiles>> {
    let kept = existing_credentials(&plan.run_dir, &plan.run, &plan.token, tls)?;
    if let (Some(kept), Some(premade)) = (&kept, premade)
        && kept != premade
    {
        anyhow::bail!(
            "--credentials differ from those the run dir keeps in {}; pass the same folder as before, or leave --credentials out to keep these",
            RunDir::new(&plan.run_dir).remote().display()
        );
    }
    Ok(kept)
}

/// `orchestrator credentials`: a run's credentials made before it starts, so a scheduler can
/// hand them out first (a shared folder, a Kubernetes Secret).
#[derive(clap::Args, Debug)]
pub struct CredentialsArgs {
    /// Folder to write credentials.toml (for joining hosts) and listener.toml (for `up
    /// --listen … --credentials DIR`) into; created owner-only, never overwritten.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// The run's id: `up` takes it from the credentials (1–64 letters, digits, '-' or '_').
    #[arg(long, value_name = "ID")]
    pub run: String,
    /// For a plain-TCP listener (`--listen tcp/…`, trusted networks only): the token alone, no
    /// certificates.
    #[arg(long)]
    pub tcp: bool,
}

pub fn make_credentials(args: &CredentialsArgs) -> Result<(), crate::exit::Failure> {
    use crate::exit::{error, usage};
    if !protocol::wire::valid_run_id(&args.run) {
        return Err(usage(anyhow::anyhow!(
            "--run '{}': use 1–64 letters, digits, '-' or '_'",
            args.run
        )));
    }
    for name in [protocol::run_dir::CREDENTIALS, protocol::run_dir::LISTENER] {
        let path = args.out.join(name);
        if path.exists() {
            return Err(usage(anyhow::anyhow!(
                "{} already exists; choose another --out (nothing was overwritten)",
                path.display()
            )));
        }
    }
    let token = protocol::token::generate()
        .map_err(|e| error(anyhow::anyhow!("cannot make a run token: {e}")))?;
    let files = new_credentials(&args.run, &token, !args.tcp).map_err(error)?;
    write_credential_files(&args.out, &files).map_err(usage)?;
    println!(
        "credentials of run {run} in {dir} (owner-only):\n  {creds}: for every joining host (`join --credentials FILE`)\n  {listener}the learner's host: `up --listen {proto}/ADDR:PORT --credentials {dir}`",
        run = args.run,
        dir = args.out.display(),
        creds = protocol::run_dir::CREDENTIALS,
        listener = if args.tcp {
            String::new()
        } else {
            format!("{}: for ", protocol::run_dir::LISTENER)
        },
        proto = if args.tcp { "tcp" } else { "tls" },
    );
    Ok(())
}

/// What [`listen`] needs, checked before the run writes or starts anything: the endpoint's
/// address can be listened on here, and a resumed run's credentials are whole.
pub fn check_listen(
    plan: &crate::run::RunPlan,
    endpoint: &Endpoint,
    premade: Option<&CredentialFiles>,
) -> anyhow::Result<()> {
    let addr = endpoint.address();
    std::net::TcpListener::bind(addr).map_err(|e| {
        anyhow::anyhow!(
            "--listen {endpoint}: cannot listen on {addr} ({e}); is another process using the port? Choose another port, or an address of this host"
        )
    })?;
    if plan.resume {
        kept_credentials(plan, endpoint.is_tls(), premade)?;
    }
    Ok(())
}

/// Starts listening for other hosts' actors of `plan`'s run (with `premade` credentials, or
/// the run dir's); prints what they need.
pub fn listen(
    plan: &crate::run::RunPlan,
    endpoint: &Endpoint,
    premade: Option<&CredentialFiles>,
) -> anyhow::Result<Listener> {
    let (run_dir, run, token) = (plan.run_dir.as_path(), plan.run.as_str(), &plan.token);
    let tls = prepare_credentials(plan, endpoint.is_tls(), premade)?;
    let max_chunk = transport::frame::max_chunk_frame(
        plan.obs_dim as u32,
        plan.act_dim as u32,
        plan.config.chunk_len,
    );
    let mut listener = Listener::start(run, endpoint, tls.as_ref(), plan.config.lease_s, max_chunk)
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
    let mut cmd = in_namespaces(&(script + then), false);
    cmd.env("CREDS", credentials);
    cmd
}

/// `sh -c SCRIPT` in fresh mount and PID namespaces (root only; `net`: a fresh network namespace
/// too, with nothing but a loopback that SCRIPT may bring up). Every process in them is killed
/// when the returned command's process dies.
pub fn in_namespaces(script: &str, net: bool) -> std::process::Command {
    let mut cmd = std::process::Command::new("unshare");
    cmd.args(["--mount", "--pid"]);
    if net {
        cmd.arg("--net");
    }
    cmd.args(["--fork", "--mount-proc", "--kill-child=SIGKILL"])
        .args(["sh", "-c", script]);
    cmd
}

/// The folder of the libmujoco the binaries were linked against (their rpath; .cargo/config.toml
/// sets it for every build).
fn mujoco_library_dir() -> Option<PathBuf> {
    option_env!("MUJOCO_DYNAMIC_LINK_DIR").map(PathBuf::from)
}
