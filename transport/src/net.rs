//! The Zenoh backend: a run's chunks, weights and control between hosts. Actors stay
//! iceoryx2-only; two bridges carry their traffic over one Zenoh link:
//!
//! - [`Listener`] runs inside `orchestrator up --listen` on the learner's host: remote chunks go
//!   into the local chunk topic, local weights go out, and remote control requests go to the
//!   orchestrator as any local client's would;
//! - [`Uplink`] is `orchestrator join`'s link on another host: it forwards control requests
//!   ([`Uplink::request`]) and, with [`Uplink::relay`], the local chunk and weights topics.
//!
//! Keys (`ppo/<run>/net/…`): `chunks` (put, reliable, blocking congestion control: never
//! dropped), `weights` (put, dropped rather than queued behind a congested link: the far side
//! keeps only the newest, and asks `weights/latest` when none came for a while), `weights/latest`
//! (a queryable with the newest snapshot, for a join that starts mid-run or missed one) and
//! `control` (a queryable: one bincode [`Request`] per query, one bincode [`Response`] per reply,
//! at a priority of its own and never blocking the listener on one host's congested link).
//! Payloads are [`crate::frame`]s. A link is `tls/…` (mutual TLS with certificates
//! [`generate_tls`] made for the run) or, on a trusted network, `tcp/…`; the run token in every
//! Hello is checked either way. How the link keeps time through a cut: [`link_lease`].

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use base64::Engine;
use protocol::wire::{Request, Response, decode, encode};
use serde::{Deserialize, Serialize};
use zenoh::Wait;
use zenoh::bytes::ZBytes;
use zenoh::handlers::FifoChannel;
use zenoh::qos::CongestionControl;

use crate::iox::{ChunkSink, ChunkTap, WeightsTap};
use crate::iox::{ClientPorts, Side};
use crate::link::{Control, TransportError};

/// Key expressions of run `run` on the network.
pub mod keys {
    pub fn chunks(run: &str) -> String {
        format!("ppo/{run}/net/chunks")
    }
    pub fn weights(run: &str) -> String {
        format!("ppo/{run}/net/weights")
    }
    pub fn weights_latest(run: &str) -> String {
        format!("ppo/{run}/net/weights/latest")
    }
    pub fn control(run: &str) -> String {
        format!("ppo/{run}/net/control")
    }
    pub fn task(run: &str) -> String {
        format!("ppo/{run}/net/task")
    }
}

fn zerr(what: &str) -> impl Fn(zenoh::Error) -> TransportError + '_ {
    move |e| TransportError::Network(format!("{what}: {e}"))
}

/// A link's address: `tls/HOST:PORT` or `tcp/HOST:PORT`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Endpoint(String);

impl Endpoint {
    pub fn parse(text: &str) -> Result<Endpoint, String> {
        let (proto, addr) = text.split_once('/').ok_or_else(|| {
            format!("'{text}' is no endpoint: write tls/HOST:PORT or tcp/HOST:PORT")
        })?;
        if !matches!(proto, "tls" | "tcp") {
            return Err(format!(
                "'{text}': the protocol must be tls (encrypted) or tcp (a trusted network only)"
            ));
        }
        let port = addr.rsplit_once(':').map(|(_, p)| p);
        if port.is_none_or(|p| p.parse::<u16>().is_err()) {
            return Err(format!("'{text}' needs a port: {proto}/HOST:PORT"));
        }
        Ok(Endpoint(text.to_string()))
    }

    pub fn is_tls(&self) -> bool {
        self.0.starts_with("tls/")
    }

    /// `HOST:PORT`, without the protocol.
    pub fn address(&self) -> &str {
        self.0.split_once('/').map_or(&self.0, |(_, a)| a)
    }

    /// The same host and port over `proto`.
    fn port(&self) -> &str {
        self.0.rsplit_once(':').map_or("", |(_, p)| p)
    }
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// One side's TLS material, PEM.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Tls {
    /// The run's own certificate authority: the only one either side trusts.
    pub ca: String,
    pub cert: String,
    pub key: String,
}

impl Tls {
    /// Why these certificates cannot be used at `now` (the run's CA or this side's own one
    /// expired, not yet valid, or unreadable), to say before a link is tried: the TLS handshake
    /// would fail with an alert that says less. `None` when both are valid.
    pub fn validity_problem(&self, now: std::time::SystemTime) -> Option<String> {
        let now = now
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs() as i64);
        let certs = [
            ("the run's CA certificate", &self.ca),
            ("this host's certificate", &self.cert),
        ];
        certs.into_iter().find_map(|(what, pem)| {
            let span = validity(pem);
            match span {
                Err(e) => Some(format!("{what} cannot be read ({e})")),
                Ok((from, to)) if now < from.timestamp() || now > to.timestamp() => {
                    let clock = x509_parser::time::ASN1Time::from_timestamp(now)
                        .map_or_else(|_| now.to_string(), |t| t.to_string());
                    let state = if now > to.timestamp() { "expired" } else { "not valid yet" };
                    Some(format!(
                        "{what} is {state}: valid from {from} to {to}, and this host's clock says {clock}"
                    ))
                }
                Ok(_) => None,
            }
        })
    }
}

/// A PEM certificate's validity span.
fn validity(
    pem: &str,
) -> Result<(x509_parser::time::ASN1Time, x509_parser::time::ASN1Time), String> {
    let (_, pem) = x509_parser::pem::parse_x509_pem(pem.as_bytes()).map_err(|e| e.to_string())?;
    let cert = pem.parse_x509().map_err(|e| e.to_string())?;
    let v = cert.validity();
    Ok((v.not_before, v.not_after))
}

/// `tls`'s [`Tls::validity_problem`] now, as the error a link is refused with.
fn check_validity(tls: Option<&Tls>, whose: &str) -> Result<(), TransportError> {
    match tls.and_then(|t| t.validity_problem(std::time::SystemTime::now())) {
        None => Ok(()),
        Some(problem) => Err(TransportError::Network(format!(
            "{whose}: {problem}; make new credentials (`orchestrator credentials`), or set this host's clock right"
        ))),
    }
}

/// What a host needs to join run `run`: `up --listen` writes it into the run dir (owner-only);
/// the user copies it to each joining host.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Credentials {
    pub run: String,
    pub token: String,
    /// The joining side's certificate, when the listener wants TLS.
    pub tls: Option<Tls>,
}

impl Credentials {
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("credentials serialize")
    }

    pub fn from_toml(text: &str) -> Result<Credentials, String> {
        toml::from_str(text)
            .map_err(|e: toml::de::Error| format!("not a credentials file ({})", e.message()))
    }
}

/// A certificate authority for one run, and the listener's and the joiners' certificates it
/// signs. The listener's certificate names `localhost` and 127.0.0.1 only: both sides check the
/// chain against the run's CA, not a host name (see [`config`]).
pub fn generate_tls(run: &str) -> Result<(Tls, Tls), String> {
    // rcgen's default span, written out: no run outlives it and no skewed clock falls outside
    // it; the run's own CA and token are what bind a peer (docs/DISTRIBUTED.md).
    let from = rcgen::date_time_ymd(1975, 1, 1).into();
    let to = rcgen::date_time_ymd(4096, 1, 1).into();
    generate_tls_valid(run, from, to)
}

/// [`generate_tls`] with certificates valid from `from` to `to` (certificates of a span a
/// site's policy asks for, or expired ones for a test).
pub fn generate_tls_valid(
    run: &str,
    from: std::time::SystemTime,
    to: std::time::SystemTime,
) -> Result<(Tls, Tls), String> {
    use rcgen::{
        BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose,
        IsCa, KeyPair, KeyUsagePurpose,
    };
    let e = |e: rcgen::Error| format!("generating the run's TLS certificates: {e}");
    let valid = |p: &mut CertificateParams| {
        p.not_before = from.into();
        p.not_after = to.into();
    };
    let mut ca = CertificateParams::new(Vec::<String>::new()).map_err(e)?;
    valid(&mut ca);
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name
        .push(DnType::CommonName, format!("ppo run {run} CA"));
    ca.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    let ca = CertifiedIssuer::self_signed(ca, KeyPair::generate().map_err(e)?).map_err(e)?;
    let leaf = |name: &str, usage: ExtendedKeyUsagePurpose| -> Result<Tls, String> {
        let mut p = CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()])
            .map_err(e)?;
        valid(&mut p);
        p.distinguished_name
            .push(DnType::CommonName, format!("ppo run {run} {name}"));
        p.extended_key_usages = vec![usage];
        let key = KeyPair::generate().map_err(e)?;
        let cert = p.signed_by(&key, &ca).map_err(e)?;
        Ok(Tls {
            ca: ca.pem(),
            cert: cert.pem(),
            key: key.serialize_pem(),
        })
    };
    Ok((
        leaf("listener", ExtendedKeyUsagePurpose::ServerAuth)?,
        leaf("joiner", ExtendedKeyUsagePurpose::ClientAuth)?,
    ))
}

/// Zenoh's lease on a link for a run whose lease is `lease_s`: a side that hears nothing from
/// the other for this long closes the link (both sides send keep-alives four times a lease). A
/// little longer than the run's lease, so a link cut for less than a lease keeps its TCP
/// connection and loses nothing, while one cut for longer ends in a fresh connection once it
/// heals, instead of waiting out TCP's doubling retransmission timer. A message that cannot be
/// queued for this long closes the link too, never sooner.
pub fn link_lease(lease_s: f64) -> Duration {
    Duration::from_secs_f64(lease_s + (lease_s / 4.0).max(1.0))
}

/// The priority of control queries, sent with congestion control Drop: replies use the query's, so a
/// reply to a host whose link is cut is dropped, not queued while the listener's control thread
/// (which answers every host) waits; above the data priority, so weights never crowd it out.
const CONTROL_PRIORITY: zenoh::qos::Priority = zenoh::qos::Priority::InteractiveHigh;

/// A Zenoh configuration: no multicast scouting, nothing listening but `listen`, the link's
/// lease ([`link_lease`]), a joiner that reconnects within a second once a link heals, and for
/// TLS the run's CA as the only trust root, mutual authentication, and no host-name check (the
/// CA is the run's own and signs nothing else).
fn config(
    listen: Option<&Endpoint>,
    connect: Option<&Endpoint>,
    tls: Option<&Tls>,
    lease: Duration,
) -> Result<zenoh::Config, TransportError> {
    let mut c = zenoh::Config::default();
    let mut set = |key: &str, value: serde_json::Value| set_config(&mut c, key, value);
    let b64 =
        |pem: &str| serde_json::Value::from(base64::engine::general_purpose::STANDARD.encode(pem));
    set(
        "mode",
        if listen.is_some() { "peer" } else { "client" }.into(),
    )?;
    set("scouting/multicast/enabled", false.into())?;
    set(
        "listen/endpoints",
        serde_json::json!(listen.map(|e| vec![e.to_string()]).unwrap_or_default()),
    )?;
    set(
        "connect/endpoints",
        serde_json::json!(connect.map(|e| vec![e.to_string()]).unwrap_or_default()),
    )?;
    // Shared memory would need both hosts' /dev/shm: never between hosts.
    set("transport/shared_memory/enabled", false.into())?;
    set(
        "transport/link/tx/lease",
        (lease.as_millis().max(1) as u64).into(),
    )?;
    set(
        "transport/link/tx/queue/congestion_control/block/wait_before_close",
        (lease.as_micros().max(1) as u64).into(),
    )?;
    // A joiner tries again every second at most, each try given 1.5 s: a try begun while the
    // link was cut would otherwise wait out TCP's SYN retransmissions (1, 3, 7 s …) after it heals.
    set(
        "connect/retry",
        serde_json::json!({"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2.0}),
    )?;
    set("transport/unicast/open_timeout", 1500.into())?;
    if let Some(tls) = tls {
        set(
            "transport/link/tls/root_ca_certificate_base64",
            b64(&tls.ca),
        )?;
        set("transport/link/tls/enable_mtls", true.into())?;
        set("transport/link/tls/verify_name_on_connect", false.into())?;
        if listen.is_some() {
            set(
                "transport/link/tls/listen_certificate_base64",
                b64(&tls.cert),
            )?;
            set(
                "transport/link/tls/listen_private_key_base64",
                b64(&tls.key),
            )?;
        } else {
            set(
                "transport/link/tls/connect_certificate_base64",
                b64(&tls.cert),
            )?;
            set(
                "transport/link/tls/connect_private_key_base64",
                b64(&tls.key),
            )?;
        }
    }
    Ok(c)
}

/// Sets one key of a Zenoh configuration.
fn set_config(
    c: &mut zenoh::Config,
    key: &str,
    value: serde_json::Value,
) -> Result<(), TransportError> {
    c.insert_json5(key, &value.to_string())
        .map_err(|e| TransportError::Network(format!("zenoh config {key}: {e}")))
}

/// How a bridge thread starts: again after it died, with a fresh stop-flag check.
type Start = Arc<dyn Fn(Arc<AtomicBool>, Ready) + Send + Sync>;

/// One bridge thread, and when it died (a panic: its loops never end otherwise).
struct Worker {
    name: String,
    start: Start,
    /// None only while it is being started again.
    handle: Option<JoinHandle<()>>,
    deaths: Vec<Instant>,
}

impl Worker {
    fn finished(&self) -> bool {
        self.handle.as_ref().is_none_or(JoinHandle::is_finished)
    }
}

/// A bridge thread that dies this many times within a minute is not started again.
pub const MAX_THREAD_DEATHS: usize = 3;

/// Threads that stop when the bridge is dropped; one that dies is started again by
/// [`Workers::revive`].
struct Workers {
    stop: Arc<AtomicBool>,
    threads: Vec<Worker>,
}

impl Workers {
    fn new() -> Workers {
        Workers {
            stop: Arc::new(AtomicBool::new(false)),
            threads: Vec::new(),
        }
    }

    /// Starts thread `name` and waits (at most 30 s) until it reports that its ports are set
    /// up, or why they could not be: a bridge is either running or an error.
    fn spawn(
        &mut self,
        name: &str,
        f: impl Fn(Arc<AtomicBool>, Ready) + Send + Sync + 'static,
    ) -> Result<(), TransportError> {
        let start: Start = Arc::new(f);
        let handle = self.start(name, &start, 0)?;
        self.threads.push(Worker {
            name: name.to_string(),
            start,
            handle: Some(handle),
            deaths: Vec::new(),
        });
        Ok(())
    }

    fn start(&self, name: &str, f: &Start, run: usize) -> Result<JoinHandle<()>, TransportError> {
        let (stop, f) = (self.stop.clone(), f.clone());
        let fail = failpoint(name, run);
        let (ready, started) = std::sync::mpsc::sync_channel(1);
        let handle = std::thread::Builder::new()
            .name(name.to_string())
            .spawn(move || {
                if fail {
                    let _ = ready.send(Ok(()));
                    panic!("failpoint PPO_FAILPOINT");
                }
                f(stop, ready)
            })
            .map_err(|e| TransportError::Network(format!("starting the {name} thread: {e}")))?;
        started
            .recv_timeout(Duration::from_secs(30))
            .map_err(|_| TransportError::Network(format!("the {name} thread did not start")))??;
        Ok(handle)
    }

    /// Starts again every thread that died, and names them with why; an error when one died
    /// [`MAX_THREAD_DEATHS`] times within a minute, or cannot be set up again.
    fn revive(&mut self) -> Result<Vec<String>, TransportError> {
        if self.stop.load(Ordering::Relaxed) {
            return Ok(Vec::new());
        }
        let mut revived = Vec::new();
        for i in 0..self.threads.len() {
            let w = &mut self.threads[i];
            if !w.finished() {
                continue;
            }
            let why = w.handle.take().map_or_else(String::new, ended);
            w.deaths.retain(|t| t.elapsed() < Duration::from_secs(60));
            w.deaths.push(Instant::now());
            let (name, start, runs) = (w.name.clone(), w.start.clone(), w.deaths.len());
            if runs >= MAX_THREAD_DEATHS {
                return Err(TransportError::Network(format!(
                    "the {name} thread died {runs} times within a minute ({why})"
                )));
            }
            self.threads[i].handle = Some(self.start(&name, &start, runs)?);
            revived.push(format!("{name} ({why})"));
        }
        Ok(revived)
    }
}

/// Why a finished thread ended: its panic's message.
fn ended(handle: JoinHandle<()>) -> String {
    match handle.join() {
        Ok(()) => "it returned".to_string(),
        Err(p) => p
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic".to_string()),
    }
}

/// Fault injection for the tests, in debug builds only: `PPO_FAILPOINT=NAME` makes bridge thread
/// NAME panic once set up, on its first start; `NAME:always` on every start.
fn failpoint(name: &str, run: usize) -> bool {
    if !cfg!(debug_assertions) {
        return false;
    }
    match std::env::var("PPO_FAILPOINT") {
        Ok(v) if v == name => run == 0,
        Ok(v) => v.strip_suffix(":always") == Some(name),
        Err(_) => false,
    }
}

impl Drop for Workers {
    /// Stops the threads; one still blocked after 2 s (a chunk held back by a learner that is
    /// gone) is left to end with the process rather than hang it.
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        let deadline = Instant::now() + Duration::from_secs(2);
        while self.threads.iter().any(|t| !t.finished()) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        for t in self.threads.drain(..) {
            if let Some(h) = t.handle.filter(JoinHandle::is_finished) {
                let _ = h.join();
            }
        }
    }
}

/// How often a bridge thread looks at its stop flag.
const POLL: Duration = Duration::from_millis(100);

/// Two settings this process's sockets need that Zenoh 1.10 cannot be told, applied to every
/// socket every quarter second (so a new one has them within that quarter second):
/// - Zenoh sets SO_LINGER (10 s) on every TCP and TLS link, and drops a closed transport's socket
///   while holding its transport manager's lock: after a cut, the close of a link with
///   unacknowledged data blocks that lock until the data is acknowledged or reset — whenever TCP
///   next retransmits, up to 10 s — and no host can connect meanwhile (eclipse-zenoh/zenoh#1101).
///   Linger goes back to the kernel's default (close returns at once, the kernel still delivers
///   what it can).
/// - A TLS link's close waits for its writer, and a writer blocked on a cut link's full send
///   buffer waits for TCP's next retransmission, which backs off (0.2 s doubling: 13 s and more
///   after a long cut, longer still when a short cut came first); meanwhile the listener takes no
///   new transport from that host. TCP_USER_TIMEOUT of `unacked` (the link's lease: data
///   unacknowledged that long means the link is dead to Zenoh anyway) makes the kernel reset
///   such a connection then, so the writer, the close and the lock are free by the heal.
fn tune_sockets(stop: &AtomicBool, ready: Ready, unacked: Duration) {
    let _ = ready.send(Ok(()));
    let unacked_ms = u32::try_from(unacked.as_millis())
        .unwrap_or(u32::MAX)
        .max(1);
    while !stop.load(Ordering::Relaxed) {
        let fds = std::fs::read_dir("/proc/self/fd")
            .into_iter()
            .flatten()
            .flatten();
        for fd in fds.filter_map(|e| e.file_name().to_str()?.parse::<i32>().ok()) {
            unlinger_fd(fd);
            bound_unacked_fd(fd, unacked_ms);
        }
        std::thread::sleep(Duration::from_millis(250));
    }
}

/// Sets TCP_USER_TIMEOUT on `fd` to `ms` if it is a TCP socket with another value.
fn bound_unacked_fd(fd: i32, ms: u32) {
    let ms: libc::c_uint = ms;
    retune(fd, libc::IPPROTO_TCP, libc::TCP_USER_TIMEOUT, ms, |&now| {
        now != ms
    });
}

/// Clears SO_LINGER on `fd` if it is a socket with it set.
fn unlinger_fd(fd: i32) {
    let off = libc::linger {
        l_onoff: 0,
        l_linger: 0,
    };
    retune(fd, libc::SOL_SOCKET, libc::SO_LINGER, off, |now| {
        now.l_onoff != 0
    });
}

/// Sets option `level`/`name` of `fd` to `want` when `fd` has the option (a socket of that
/// kind) and `stale` says its value is not what this process wants; anything else (not a
/// socket, another kind, an fd closed meanwhile) is left alone.
fn retune<T: Copy>(fd: i32, level: i32, name: i32, want: T, stale: impl Fn(&T) -> bool) {
    let mut now = want;
    let size = std::mem::size_of::<T>() as libc::socklen_t;
    let mut len = size;
    // SAFETY: `now` and `len` are valid for the call and `T` is the option's plain C type; an
    // fd without the option only makes the call fail.
    let got = unsafe { libc::getsockopt(fd, level, name, (&raw mut now).cast(), &mut len) };
    if got == 0 && len == size && stale(&now) {
        // SAFETY: as above; an fd reused by another socket of the kind since the check gets the
        // value this process wants on all of its sockets of that kind.
        unsafe { libc::setsockopt(fd, level, name, (&raw const want).cast(), size) };
    }
}

/// Sends `ready` once the thread's first step is done (or failed: the error).
type Ready = std::sync::mpsc::SyncSender<Result<(), TransportError>>;

/// Reports a thread's set-up to its starter; the ports when they could be made.
fn report<T>(ready: Ready, setup: Result<T, TransportError>) -> Option<T> {
    match setup {
        Ok(ports) => {
            let _ = ready.send(Ok(()));
            Some(ports)
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            None
        }
    }
}

/// The learner host's side of the network: `up --listen`.
pub struct Listener {
    // Dropped first: the threads stop before the session closes.
    workers: Workers,
    _session: zenoh::Session,
    run: String,
    refused: Arc<Counters>,
}

/// What the listener refused from other hosts before it reached the run: chunk frames that are
/// malformed or larger than any actor of the run sends, and control requests undecodable or not
/// for another host to make ([`Request::refused_from_another_host`]). What the run itself
/// refuses is counted where it is (Hellos by the orchestrator, chunks by the learner), and what
/// the listener's access rules drop ([`access_rules`]) never arrives.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Refusals {
    pub chunks: u64,
    pub requests: u64,
}

#[derive(Debug, Default)]
struct Counters {
    chunks: AtomicU64,
    requests: AtomicU64,
}

/// What other hosts may do on the listener's session, and what it sends them (Zenoh's access
/// control, deny unless listed): a joining host puts chunks, asks the control, newest-weights
/// and task queryables, and subscribes to weights; nothing else — it cannot publish weights to
/// the other hosts, answer their queries, or read their chunks. The listener sends weights,
/// replies and the declarations those need.
fn access_rules(run: &str) -> serde_json::Value {
    let (chunks, weights) = (keys::chunks(run), keys::weights(run));
    let asked = [
        keys::control(run),
        keys::weights_latest(run),
        keys::task(run),
    ];
    let rule = |id: &str, flow: &str, messages: &[&str], keys: &[String]| {
        serde_json::json!({"id": id, "permission": "allow", "flows": [flow],
                           "messages": messages, "key_exprs": keys})
    };
    let rules = [
        rule(
            "hosts-send-chunks",
            "ingress",
            &["put"],
            std::slice::from_ref(&chunks),
        ),
        rule("hosts-ask", "ingress", &["query"], &asked),
        rule(
            "hosts-take-weights",
            "ingress",
            &["declare_subscriber"],
            std::slice::from_ref(&weights),
        ),
        rule("run-sends-weights", "egress", &["put"], &[weights]),
        rule(
            "run-answers",
            "egress",
            &["reply", "declare_queryable"],
            &asked,
        ),
        rule(
            "run-takes-chunks",
            "egress",
            &["declare_subscriber"],
            &[chunks],
        ),
    ];
    let ids: Vec<&serde_json::Value> = rules.iter().map(|r| &r["id"]).collect();
    serde_json::json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": "every-host"}],
        "policies": [{"rules": ids, "subjects": ["every-host"]}],
    })
}

impl Listener {
    /// Listens on `endpoint` for run `run`, whose services this process created and whose
    /// lease is `lease_s`. `tls` is the listener's material (required for `tls/` endpoints).
    /// `max_chunk`: the bytes of the largest chunk frame the run's actors send
    /// ([`crate::frame::max_chunk_frame`]); nothing larger is taken from another host.
    pub fn start(
        run: &str,
        endpoint: &Endpoint,
        tls: Option<&Tls>,
        lease_s: f64,
        max_chunk: usize,
    ) -> Result<Listener, TransportError> {
        if endpoint.is_tls() != tls.is_some() {
            return Err(TransportError::Network(format!(
                "{endpoint}: TLS material is needed for tls/ endpoints and only for them"
            )));
        }
        check_validity(tls, "the listener's credentials")?;
        let lease = link_lease(lease_s);
        let mut c = config(Some(endpoint), None, tls, lease)?;
        set_config(&mut c, "access_control", access_rules(run))?;
        // A message is reassembled in memory before anyone looks at it: no bigger than the
        // largest chunk or control message (and Zenoh's framing), instead of Zenoh's 1 GiB.
        let max_message = max_chunk.max(protocol::wire::CONTROL_LIMIT) + (64 << 10);
        set_config(
            &mut c,
            "transport/link/rx/max_message_size",
            max_message.into(),
        )?;
        let session = zenoh::open(c).wait().map_err(zerr(&format!(
            "listening on {endpoint} (is the port free?)"
        )))?;
        let mut workers = Workers::new();
        workers.spawn("net-sockets", move |stop, ready| {
            tune_sockets(&stop, ready, lease);
        })?;
        // Chunks first: its publisher exists before any weights leave, so the learner's chunk
        // subscriber knows it before a remote actor holds weights (the iceoryx2 handshake).
        let refused = Arc::new(Counters::default());
        let (s, r, n) = (session.clone(), run.to_string(), refused.clone());
        workers.spawn("net-chunks-in", move |stop, ready| {
            chunks_in(&s, &r, max_chunk, &n.chunks, &stop, ready)
        })?;
        let (s, r) = (session.clone(), run.to_string());
        workers.spawn("net-weights-out", move |stop, ready| {
            weights_out(&s, &r, &stop, ready)
        })?;
        let (s, r, n) = (session.clone(), run.to_string(), refused.clone());
        workers.spawn("net-control", move |stop, ready| {
            control_in(&s, &r, &n.requests, &stop, ready)
        })?;
        Ok(Listener {
            workers,
            _session: session,
            run: run.to_string(),
            refused,
        })
    }

    /// What the listener refused so far.
    pub fn refusals(&self) -> Refusals {
        Refusals {
            chunks: self.refused.chunks.load(Ordering::Relaxed),
            requests: self.refused.requests.load(Ordering::Relaxed),
        }
    }

    /// Starts again any of the bridge's threads that died (a panic): their names and why, for
    /// the caller to report; an error when one keeps dying or cannot be set up again, and the
    /// run cannot go on with its link to other hosts half working.
    pub fn revive(&mut self) -> Result<Vec<String>, TransportError> {
        self.workers.revive()
    }

    /// Serves the run's task bundle (`protocol::task_bundle::pack`'s bytes) to joining hosts
    /// that present the run token, so they need no copy of the robot.
    pub fn serve_task(&mut self, token: String, bundle: Vec<u8>) -> Result<(), TransportError> {
        let (s, r) = (self._session.clone(), self.run.clone());
        self.workers.spawn("net-task", move |stop, ready| {
            task_out(&s, &r, &token, &bundle, &stop, ready)
        })
    }
}

/// Answers queries for the task bundle: its bytes to a query carrying the run token.
fn task_out(
    s: &zenoh::Session,
    run: &str,
    token: &str,
    bundle: &[u8],
    stop: &AtomicBool,
    ready: Ready,
) {
    let setup = s
        .declare_queryable(keys::task(run))
        .with(FifoChannel::new(16))
        .wait()
        .map_err(zerr("serving the task bundle"));
    let Some(queryable) = report(ready, setup) else {
        return;
    };
    while !stop.load(Ordering::Relaxed) {
        let Ok(Some(query)) = queryable.recv_timeout(POLL) else {
            continue;
        };
        let presented = query
            .payload()
            .map(|p| String::from_utf8_lossy(&p.to_bytes()).into_owned())
            .unwrap_or_default();
        let reply = if protocol::token::matches(&presented, token) {
            query
                .reply(query.key_expr().clone(), bundle.to_vec())
                .wait()
        } else {
            tracing::warn!("refused the task bundle to a host with a wrong run token");
            query.reply_err("a wrong run token").wait()
        };
        if let Err(e) = reply {
            tracing::warn!("sending the task bundle: {e}");
        }
    }
}

/// Which snapshot a weights frame holds: its learner, round and policy version.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct WeightsId {
    learner: u64,
    round: u64,
    version: u64,
}

impl WeightsId {
    fn of(frame: &[u8]) -> Option<WeightsId> {
        let h = crate::frame::read_weights(frame).ok()?.header;
        Some(WeightsId {
            learner: h.learner_instance,
            round: h.round,
            version: h.policy_version,
        })
    }

    fn to_bytes(self) -> Vec<u8> {
        [self.learner, self.round, self.version]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect()
    }

    fn from_bytes(bytes: &[u8]) -> Option<WeightsId> {
        let bytes: &[u8; 24] = bytes.try_into().ok()?;
        let field = |i: usize| {
            let mut f = [0u8; 8];
            f.copy_from_slice(&bytes[8 * i..8 * i + 8]);
            u64::from_le_bytes(f)
        };
        Some(WeightsId {
            learner: field(0),
            round: field(1),
            version: field(2),
        })
    }
}

/// Remote chunks → the local chunk topic, in arrival order; blocks (and so holds back the
/// network) while the learner's buffer is full. A frame larger than `max_chunk` or malformed is
/// refused and counted in `refused`, before anything is allocated for it in shared memory.
fn chunks_in(
    s: &zenoh::Session,
    run: &str,
    max_chunk: usize,
    refused: &AtomicU64,
    stop: &AtomicBool,
    ready: Ready,
) {
    let setup = || -> Result<_, TransportError> {
        let sink = ChunkSink::open(run)?;
        let sub = s
            .declare_subscriber(keys::chunks(run))
            .with(FifoChannel::new(256))
            .wait()
            .map_err(zerr("subscribing to chunks"))?;
        Ok((sink, sub))
    };
    let Some((sink, sub)) = report(ready, setup()) else {
        return;
    };
    let mut lines = stdio::Throttle::new(Duration::from_secs(1));
    while !stop.load(Ordering::Relaxed) {
        let Ok(Some(sample)) = sub.recv_timeout(POLL) else {
            continue;
        };
        let bytes = sample.payload().to_bytes();
        let frame = if bytes.len() > max_chunk {
            Err(format!(
                "{} bytes, more than the run's largest chunk ({max_chunk} bytes)",
                bytes.len()
            ))
        } else {
            crate::frame::read_chunk(&bytes)
        };
        match frame {
            Ok(frame) => {
                if let Err(e) = sink.publish(&frame) {
                    tracing::error!("a remote chunk could not be handed to the learner: {e}");
                }
            }
            Err(why) => {
                refused.fetch_add(1, Ordering::Relaxed);
                if let Some(n) = lines.admit() {
                    tracing::warn!("a remote chunk refused: {why}{}", stdio::left_out(n));
                }
            }
        }
    }
}

/// Local weights → the network, and the newest kept for joins that start mid-run or missed
/// one. Dropped, not queued, behind a congested link: a put that waited on one host's cut link
/// would hold every other host's weights.
fn weights_out(s: &zenoh::Session, run: &str, stop: &AtomicBool, ready: Ready) {
    let setup = || -> Result<_, TransportError> {
        let tap = WeightsTap::open(run)?;
        let publisher = s
            .declare_publisher(keys::weights(run))
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(zerr("publishing weights"))?;
        // Answered on this thread, never in Zenoh's own: a reply that waits on a cut link must
        // not hold a thread of the runtime that accepts the other hosts' links.
        let queryable = s
            .declare_queryable(keys::weights_latest(run))
            .with(FifoChannel::new(64))
            .wait()
            .map_err(zerr("answering for the newest weights"))?;
        Ok((tap, publisher, queryable))
    };
    let Some((tap, publisher, queryable)) = report(ready, setup()) else {
        return;
    };
    let mut latest: Option<(WeightsId, ZBytes)> = None;
    while !stop.load(Ordering::Relaxed) {
        while let Ok(Some(q)) = queryable.try_recv() {
            let has = q
                .payload()
                .and_then(|p| WeightsId::from_bytes(&p.to_bytes()));
            // No reply when the asker holds these already.
            if let Some((id, bytes)) = latest.as_ref().filter(|(id, _)| has != Some(*id)) {
                let _ = q.reply(q.key_expr().clone(), bytes.clone()).wait();
                tracing::debug!(version = id.version, "newest weights sent on request");
            }
        }
        match tap.newest(POLL) {
            Ok(Some(frame)) => {
                let id = WeightsId::of(&frame);
                let bytes = ZBytes::from(frame);
                latest = id.map(|id| (id, bytes.clone()));
                if let Err(e) = publisher.put(bytes).wait() {
                    tracing::error!("sending weights to other hosts: {e}");
                }
            }
            Ok(None) => {}
            Err(e) => {
                tracing::error!("reading the run's weights for other hosts: {e}");
                std::thread::sleep(POLL);
            }
        }
    }
}

/// Remote control requests → the orchestrator, one at a time, answered in order; one that is
/// undecodable or not another host's to make is answered with an error and counted in
/// `refused`, never passed on.
fn control_in(s: &zenoh::Session, run: &str, refused: &AtomicU64, stop: &AtomicBool, ready: Ready) {
    let setup = || -> Result<_, TransportError> {
        let client = ClientPorts::open(run, Side::Client)?;
        let queryable = s
            .declare_queryable(keys::control(run))
            .with(FifoChannel::new(256))
            .wait()
            .map_err(zerr("answering control requests"))?;
        Ok((client, queryable))
    };
    let Some((client, queryable)) = report(ready, setup()) else {
        return;
    };
    let mut lines = stdio::Throttle::new(Duration::from_secs(1));
    while !stop.load(Ordering::Relaxed) {
        let Ok(Some(query)) = queryable.recv_timeout(POLL) else {
            continue;
        };
        let req = query
            .payload()
            .and_then(|p| decode::<Request>(&p.to_bytes()));
        let why = match &req {
            None => Some("an undecodable request (another build?)"),
            Some(req) => req.refused_from_another_host(),
        };
        let (Some(req), None) = (req, why) else {
            refused.fetch_add(1, Ordering::Relaxed);
            let why = why.unwrap_or_default();
            if let Some(n) = lines.admit() {
                tracing::warn!(
                    "a request from another host refused: {why}{}",
                    stdio::left_out(n)
                );
            }
            let _ = query.reply_err(why).wait();
            continue;
        };
        let timeout = match req {
            Request::Heartbeat { .. } => Duration::from_secs(10),
            _ => crate::link::CONTROL_TIMEOUT,
        };
        match client.request(&req, timeout) {
            Ok(resp) => {
                let _ = query.reply(query.key_expr().clone(), encode(&resp)).wait();
            }
            Err(e) => {
                let _ = query.reply_err(format!("the orchestrator: {e}")).wait();
            }
        }
    }
}

/// `orchestrator join`'s link to the learner's host.
#[derive(Clone)]
pub struct Uplink {
    session: zenoh::Session,
    run: String,
    endpoint: Endpoint,
    /// The link's lease ([`link_lease`]).
    lease: Duration,
}

impl Uplink {
    /// Connects to `endpoint` with `credentials`' TLS material (needed for `tls/`, refused for
    /// `tcp/`: a plain link never carries a run's credentials by accident), for a run whose
    /// lease is `lease_s` (the link's own lease follows it: [`link_lease`]).
    pub fn connect(
        endpoint: &Endpoint,
        credentials: &Credentials,
        lease_s: f64,
    ) -> Result<Uplink, TransportError> {
        let tls = match (endpoint.is_tls(), &credentials.tls) {
            (true, Some(t)) => Some(t),
            (true, None) => {
                return Err(TransportError::Network(format!(
                    "{endpoint} is TLS, but the credentials file has no certificate (the run listens on tcp/?)"
                )));
            }
            (false, Some(_)) => {
                return Err(TransportError::Network(format!(
                    "the run listens with TLS (its credentials hold certificates): connect with tls/…:{}, not {endpoint}",
                    endpoint.port()
                )));
            }
            (false, None) => None,
        };
        check_validity(tls, "the credentials file")?;
        let lease = link_lease(lease_s);
        let mut c = config(None, Some(endpoint), tls, lease)?;
        set_config(&mut c, "connect/timeout_ms", 10_000.into())?;
        let session = zenoh::open(c).wait().map_err(|e| {
            TransportError::Network(format!(
                "could not connect to {endpoint} ({e}); is `up --listen` running there, with this protocol (tls/ or tcp/)?"
            ))
        })?;
        Ok(Uplink {
            session,
            run: credentials.run.clone(),
            endpoint: endpoint.clone(),
            lease,
        })
    }

    /// One control request to the run's orchestrator over the network.
    pub fn request(&self, req: &Request, timeout: Duration) -> Result<Response, TransportError> {
        let replies = self
            .session
            .get(keys::control(&self.run))
            .payload(encode(req))
            .priority(CONTROL_PRIORITY)
            .congestion_control(CongestionControl::Drop)
            .timeout(timeout)
            .wait()
            .map_err(zerr("sending a control request"))?;
        match replies.recv() {
            Ok(reply) => match reply.result() {
                Ok(sample) => {
                    decode(&sample.payload().to_bytes()).ok_or(TransportError::Undecodable)
                }
                Err(e) => {
                    let why = String::from_utf8_lossy(&e.payload().to_bytes()).into_owned();
                    // Zenoh's own error reply when the query's timeout passed.
                    Err(if why == "Timeout" {
                        TransportError::Network(format!(
                            "no answer from {} within {timeout:?}",
                            self.endpoint
                        ))
                    } else {
                        TransportError::Unexpected(why)
                    })
                }
            },
            Err(_) => Err(TransportError::NoRemoteRun {
                run: self.run.clone(),
                endpoint: self.endpoint.to_string(),
            }),
        }
    }

    /// The run's task bundle (see [`Listener::serve_task`]), for a run whose task is a file.
    pub fn task_bundle(&self, token: &str, timeout: Duration) -> Result<Vec<u8>, TransportError> {
        let replies = self
            .session
            .get(keys::task(&self.run))
            .payload(token.as_bytes().to_vec())
            .timeout(timeout)
            .wait()
            .map_err(zerr("asking for the task bundle"))?;
        match replies.recv() {
            Ok(reply) => match reply.result() {
                Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
                Err(e) => Err(TransportError::Unexpected(format!(
                    "the run refused its task bundle: {}",
                    String::from_utf8_lossy(&e.payload().to_bytes())
                ))),
            },
            Err(_) => Err(TransportError::Network(format!(
                "the run at {} did not send its task bundle within {timeout:?}",
                self.endpoint
            ))),
        }
    }

    /// Bridges this host's run services (created by the caller) to the network until dropped:
    /// local chunks go out reliably; the newest weights come in, asked for when none came for
    /// `ask_after` (a join starting mid-run, or weights dropped on a congested or cut link).
    pub fn relay(&self, ask_after: Duration) -> Result<Relay, TransportError> {
        let newest: Arc<Mutex<Option<Vec<u8>>>> = Arc::default();
        let mut workers = Workers::new();
        let lease = self.lease;
        workers.spawn("net-sockets", move |stop, ready| {
            tune_sockets(&stop, ready, lease);
        })?;
        let (s, r, n) = (self.session.clone(), self.run.clone(), newest.clone());
        workers.spawn("net-weights-in", move |stop, ready| {
            weights_in(&s, &r, &n, ask_after, &stop, ready)
        })?;
        let (s, r) = (self.session.clone(), self.run.clone());
        workers.spawn("net-chunks-out", move |stop, ready| {
            chunks_out(&s, &r, &newest, &stop, ready)
        })?;
        Ok(Relay { workers })
    }
}

/// The join host's data bridge; stops when dropped.
pub struct Relay {
    workers: Workers,
}

impl Relay {
    /// As [`Listener::revive`].
    pub fn revive(&mut self) -> Result<Vec<String>, TransportError> {
        self.workers.revive()
    }
}

/// Network weights → the newest slot, then a wake-up for the relay thread. With none for
/// `ask_after`, asks the listener for its newest (it answers only if they are not the ones this
/// side holds): at the start, and after weights were dropped on the way.
fn weights_in(
    s: &zenoh::Session,
    run: &str,
    newest: &Mutex<Option<Vec<u8>>>,
    ask_after: Duration,
    stop: &AtomicBool,
    ready: Ready,
) {
    let setup = || -> Result<_, TransportError> {
        let waker = crate::iox::Waker::learner(run)?;
        let sub = s
            .declare_subscriber(keys::weights(run))
            .with(zenoh::handlers::RingChannel::new(1))
            .wait()
            .map_err(zerr("subscribing to weights"))?;
        Ok((waker, sub))
    };
    let Some((waker, sub)) = report(ready, setup()) else {
        return;
    };
    let mut held: Option<WeightsId> = None;
    let mut asked = Instant::now() - ask_after;
    let mut came = Instant::now() - ask_after;
    while !stop.load(Ordering::Relaxed) {
        let bytes = match sub.recv_timeout(POLL) {
            Ok(Some(sample)) => Some(sample.payload().to_bytes().into_owned()),
            _ if came.elapsed() >= ask_after && asked.elapsed() >= ask_after => {
                asked = Instant::now();
                ask_latest(s, run, held, ask_after)
            }
            _ => None,
        };
        let Some(bytes) = bytes else {
            continue;
        };
        came = Instant::now();
        let id = WeightsId::of(&bytes);
        if id.is_some() && id == held {
            continue;
        }
        held = id;
        if let Ok(mut n) = newest.lock() {
            *n = Some(bytes);
        }
        if let Err(e) = waker.wake() {
            tracing::error!("waking the relay: {e}");
        }
    }
}

/// The listener's newest weights, unless they are `held` already (then no reply).
fn ask_latest(
    s: &zenoh::Session,
    run: &str,
    held: Option<WeightsId>,
    timeout: Duration,
) -> Option<Vec<u8>> {
    let replies = s
        .get(keys::weights_latest(run))
        .payload(held.map(WeightsId::to_bytes).unwrap_or_default())
        .congestion_control(CongestionControl::Drop)
        .timeout(timeout)
        .wait()
        .ok()?;
    let sample = replies.recv().ok()?.into_result().ok()?;
    Some(sample.payload().to_bytes().into_owned())
}

/// Local chunks → the network (blocking when it is congested: nothing is dropped); newest
/// weights → the local weights topic.
fn chunks_out(
    s: &zenoh::Session,
    run: &str,
    newest: &Mutex<Option<Vec<u8>>>,
    stop: &AtomicBool,
    ready: Ready,
) {
    let setup = || -> Result<_, TransportError> {
        let tap = ChunkTap::open(run)?;
        let publisher = s
            .declare_publisher(keys::chunks(run))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(zerr("publishing chunks"))?;
        Ok((tap, publisher))
    };
    let Some((tap, publisher)) = report(ready, setup()) else {
        return;
    };
    let mut last_error = Instant::now() - Duration::from_secs(60);
    while !stop.load(Ordering::Relaxed) {
        let weights = newest.lock().ok().and_then(|mut n| n.take());
        if let Some(bytes) = weights {
            let delivered = crate::frame::read_weights(&bytes)
                .map_err(TransportError::Network)
                .and_then(|f| tap.publish_weights(&f));
            if let Err(e) = delivered {
                tracing::error!("weights from the learner's host not delivered: {e}");
            }
        }
        let sent = tap.drain(|frame| {
            if let Err(e) = publisher.put(frame).wait()
                && last_error.elapsed() > Duration::from_secs(5)
            {
                last_error = Instant::now();
                tracing::error!("a chunk could not be sent to the learner's host: {e}");
            }
        });
        if let Err(e) = sent {
            tracing::error!("reading this host's chunks: {e}");
        }
        if let Err(e) = tap.wait(POLL) {
            tracing::error!("waiting for chunks: {e}");
            std::thread::sleep(POLL);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::WeightsId;
    use std::time::{Duration, SystemTime};

    #[test]
    fn certificates_out_of_their_span_are_named_with_it_before_a_link_is_tried() {
        let day = Duration::from_secs(86_400);
        let now = SystemTime::now();
        let (listener, joiner) = super::generate_tls("r").expect("certificates");
        assert_eq!(listener.validity_problem(now), None);
        assert_eq!(joiner.validity_problem(now), None);
        assert!(super::check_validity(Some(&joiner), "join").is_ok());
        let (_, expired) =
            super::generate_tls_valid("r", now - 30 * day, now - day).expect("certificates");
        let why = expired.validity_problem(now).expect("expired");
        assert!(
            why.contains("CA certificate is expired: valid from"),
            "{why}"
        );
        assert!(why.contains("this host's clock says"), "{why}");
        let (_, early) =
            super::generate_tls_valid("r", now + day, now + 30 * day).expect("certificates");
        let why = early.validity_problem(now).expect("not yet");
        assert!(why.contains("not valid yet"), "{why}");
        let err = super::check_validity(Some(&early), "the credentials file").expect_err("early");
        assert!(
            err.to_string().contains("orchestrator credentials"),
            "{err}"
        );
        let mut garbled = joiner.clone();
        garbled.cert = "-----BEGIN CERTIFICATE-----\nAAAA\n-----END CERTIFICATE-----\n".into();
        let why = garbled.validity_problem(now).expect("unreadable");
        assert!(
            why.contains("this host's certificate cannot be read"),
            "{why}"
        );
    }

    #[test]
    fn a_weights_id_is_three_little_endian_u64s() {
        let id = WeightsId {
            learner: 1,
            round: 0x0203,
            version: u64::MAX,
        };
        let mut want = vec![1, 0, 0, 0, 0, 0, 0, 0, 3, 2, 0, 0, 0, 0, 0, 0];
        want.extend([0xff; 8]);
        assert_eq!(id.to_bytes(), want);
        assert_eq!(WeightsId::from_bytes(&want), Some(id));
        assert_eq!(WeightsId::from_bytes(&want[..23]), None);
        assert_eq!(WeightsId::from_bytes(&[]), None);
    }
}
