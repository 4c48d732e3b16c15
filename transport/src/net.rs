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
//! dropped), `weights` (put; the far side keeps only the newest), `weights/latest` (a queryable
//! with the newest snapshot, for a join that starts mid-run) and `control` (a queryable: one
//! bincode [`Request`] per query, one bincode [`Response`] per reply). Payloads are
//! [`crate::frame`]s. A link is `tls/…` (mutual TLS with certificates [`generate_tls`] made for
//! the run) or, on a trusted network, `tcp/…`; the run token in every Hello is checked either way.

use std::sync::atomic::{AtomicBool, Ordering};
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
use crate::{ClientPorts, Control, Side, TransportError};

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
        toml::from_str(text).map_err(|e| format!("not a credentials file: {e}"))
    }
}

/// A certificate authority for one run, and the listener's and the joiners' certificates it
/// signs. The listener's certificate names `localhost` and 127.0.0.1 only: both sides check the
/// chain against the run's CA, not a host name (see [`config`]).
pub fn generate_tls(run: &str) -> Result<(Tls, Tls), String> {
    use rcgen::{
        BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose,
        IsCa, KeyPair, KeyUsagePurpose,
    };
    let e = |e: rcgen::Error| format!("generating the run's TLS certificates: {e}");
    let mut ca = CertificateParams::new(Vec::<String>::new()).map_err(e)?;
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

/// A Zenoh configuration: no multicast scouting, nothing listening but `listen`, and
/// for TLS the run's CA as the only trust root, mutual authentication, and no host-name check
/// (the CA is the run's own and signs nothing else).
fn config(
    listen: Option<&Endpoint>,
    connect: Option<&Endpoint>,
    tls: Option<&Tls>,
) -> Result<zenoh::Config, TransportError> {
    let mut c = zenoh::Config::default();
    let mut set = |key: &str, value: serde_json::Value| {
        c.insert_json5(key, &value.to_string())
            .map_err(|e| TransportError::Network(format!("zenoh config {key}: {e}")))
    };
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

/// Threads that stop when the bridge is dropped.
struct Workers {
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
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
        f: impl FnOnce(Arc<AtomicBool>, Ready) + Send + 'static,
    ) -> Result<(), TransportError> {
        let stop = self.stop.clone();
        let (ready, started) = std::sync::mpsc::sync_channel(1);
        let handle = std::thread::Builder::new()
            .name(name.to_string())
            .spawn(move || f(stop, ready))
            .map_err(|e| TransportError::Network(format!("starting the {name} thread: {e}")))?;
        self.threads.push(handle);
        started
            .recv_timeout(Duration::from_secs(30))
            .map_err(|_| TransportError::Network(format!("the {name} thread did not start")))?
    }
}

impl Drop for Workers {
    /// Stops the threads; one still blocked after 2 s (a chunk held back by a learner that is
    /// gone) is left to end with the process rather than hang it.
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        let deadline = Instant::now() + Duration::from_secs(2);
        while self.threads.iter().any(|t| !t.is_finished()) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        for t in self.threads.drain(..) {
            if t.is_finished() {
                let _ = t.join();
            }
        }
    }
}

/// How often a bridge thread looks at its stop flag.
const POLL: Duration = Duration::from_millis(100);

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
    _workers: Workers,
    _session: zenoh::Session,
    run: String,
}

impl Listener {
    /// Listens on `endpoint` for run `run`, whose services this process created. `tls` is the
    /// listener's material (required for `tls/` endpoints).
    pub fn start(
        run: &str,
        endpoint: &Endpoint,
        tls: Option<&Tls>,
    ) -> Result<Listener, TransportError> {
        if endpoint.is_tls() != tls.is_some() {
            return Err(TransportError::Network(format!(
                "{endpoint}: TLS material is needed for tls/ endpoints and only for them"
            )));
        }
        let session = zenoh::open(config(Some(endpoint), None, tls)?)
            .wait()
            .map_err(zerr(&format!(
                "listening on {endpoint} (is the port free?)"
            )))?;
        let mut workers = Workers::new();
        // Chunks first: its publisher exists before any weights leave, so the learner's chunk
        // subscriber knows it before a remote actor holds weights (the iceoryx2 handshake).
        let (s, r) = (session.clone(), run.to_string());
        workers.spawn("net-chunks-in", move |stop, ready| {
            chunks_in(&s, &r, &stop, ready)
        })?;
        let (s, r) = (session.clone(), run.to_string());
        workers.spawn("net-weights-out", move |stop, ready| {
            weights_out(&s, &r, &stop, ready)
        })?;
        let (s, r) = (session.clone(), run.to_string());
        workers.spawn("net-control", move |stop, ready| {
            control_in(&s, &r, &stop, ready)
        })?;
        Ok(Listener {
            _workers: workers,
            _session: session,
            run: run.to_string(),
        })
    }

    /// Serves the run's task bundle (`protocol::task_bundle::pack`'s bytes) to joining hosts
    /// that present the run token, so they need no copy of the robot.
    pub fn serve_task(&mut self, token: String, bundle: Vec<u8>) -> Result<(), TransportError> {
        let (s, r) = (self._session.clone(), self.run.clone());
        self._workers.spawn("net-task", move |stop, ready| {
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

/// Remote chunks → the local chunk topic, in arrival order; blocks (and so holds back the
/// network) while the learner's buffer is full.
fn chunks_in(s: &zenoh::Session, run: &str, stop: &AtomicBool, ready: Ready) {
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
    while !stop.load(Ordering::Relaxed) {
        let Ok(Some(sample)) = sub.recv_timeout(POLL) else {
            continue;
        };
        let bytes = sample.payload().to_bytes();
        match crate::frame::read_chunk(&bytes) {
            Ok(frame) => {
                if let Err(e) = sink.publish(&frame) {
                    tracing::error!("a remote chunk could not be handed to the learner: {e}");
                }
            }
            Err(why) => tracing::warn!("a remote chunk refused: {why}"),
        }
    }
}

/// Local weights → the network, and the newest kept for joins that start mid-run.
fn weights_out(s: &zenoh::Session, run: &str, stop: &AtomicBool, ready: Ready) {
    let latest: Arc<Mutex<Option<ZBytes>>> = Arc::default();
    let setup = || -> Result<_, TransportError> {
        let tap = WeightsTap::open(run)?;
        let publisher = s
            .declare_publisher(keys::weights(run))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(zerr("publishing weights"))?;
        let newest = latest.clone();
        let queryable = s
            .declare_queryable(keys::weights_latest(run))
            .callback(move |q| {
                let held = newest.lock().ok().and_then(|l| l.clone());
                if let Some(bytes) = held {
                    let _ = q.reply(q.key_expr().clone(), bytes).wait();
                }
            })
            .wait()
            .map_err(zerr("answering for the newest weights"))?;
        Ok((tap, publisher, queryable))
    };
    let Some((tap, publisher, _queryable)) = report(ready, setup()) else {
        return;
    };
    while !stop.load(Ordering::Relaxed) {
        match tap.newest(POLL) {
            Ok(Some(frame)) => {
                let bytes = ZBytes::from(frame);
                if let Ok(mut l) = latest.lock() {
                    *l = Some(bytes.clone());
                }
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

/// Remote control requests → the orchestrator, one at a time, answered in order.
fn control_in(s: &zenoh::Session, run: &str, stop: &AtomicBool, ready: Ready) {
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
    while !stop.load(Ordering::Relaxed) {
        let Ok(Some(query)) = queryable.recv_timeout(POLL) else {
            continue;
        };
        let req = query
            .payload()
            .and_then(|p| decode::<Request>(&p.to_bytes()));
        let Some(req) = req else {
            let _ = query
                .reply_err("an undecodable request (another build?)")
                .wait();
            continue;
        };
        let timeout = match req {
            Request::Heartbeat { .. } => Duration::from_secs(10),
            _ => crate::CONTROL_TIMEOUT,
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
}

impl Uplink {
    /// Connects to `endpoint` with `credentials`' TLS material (needed for `tls/`, refused for
    /// `tcp/`: a plain link never carries a run's credentials by accident).
    pub fn connect(
        endpoint: &Endpoint,
        credentials: &Credentials,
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
        let mut c = config(None, Some(endpoint), tls)?;
        c.insert_json5("connect/timeout_ms", "10000")
            .map_err(|e| TransportError::Network(format!("zenoh config: {e}")))?;
        let session = zenoh::open(c).wait().map_err(|e| {
            TransportError::Network(format!(
                "could not connect to {endpoint} ({e}); is `up --listen` running there, with this protocol (tls/ or tcp/)?"
            ))
        })?;
        Ok(Uplink {
            session,
            run: credentials.run.clone(),
            endpoint: endpoint.clone(),
        })
    }

    /// One control request to the run's orchestrator over the network.
    pub fn request(&self, req: &Request, timeout: Duration) -> Result<Response, TransportError> {
        let replies = self
            .session
            .get(keys::control(&self.run))
            .payload(encode(req))
            .timeout(timeout)
            .wait()
            .map_err(zerr("sending a control request"))?;
        match replies.recv() {
            Ok(reply) => match reply.result() {
                Ok(sample) => {
                    decode(&sample.payload().to_bytes()).ok_or(TransportError::Undecodable)
                }
                Err(e) => Err(TransportError::Unexpected(
                    String::from_utf8_lossy(&e.payload().to_bytes()).into_owned(),
                )),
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
    /// local chunks go out reliably; the newest weights come in.
    pub fn relay(&self) -> Result<Relay, TransportError> {
        let newest: Arc<Mutex<Option<Vec<u8>>>> = Arc::default();
        let mut workers = Workers::new();
        // The weights a join starting mid-run begins with.
        if let Ok(replies) = self
            .session
            .get(keys::weights_latest(&self.run))
            .timeout(Duration::from_secs(5))
            .wait()
            && let Ok(reply) = replies.recv()
            && let Ok(sample) = reply.result()
            && let Ok(mut n) = newest.lock()
        {
            *n = Some(sample.payload().to_bytes().into_owned());
        }
        let (s, r, n) = (self.session.clone(), self.run.clone(), newest.clone());
        workers.spawn("net-weights-in", move |stop, ready| {
            weights_in(&s, &r, &n, &stop, ready)
        })?;
        let (s, r) = (self.session.clone(), self.run.clone());
        workers.spawn("net-chunks-out", move |stop, ready| {
            chunks_out(&s, &r, &newest, &stop, ready)
        })?;
        Ok(Relay { _workers: workers })
    }
}

/// The join host's data bridge; stops when dropped.
pub struct Relay {
    _workers: Workers,
}

/// Network weights → the newest slot, then a wake-up for the relay thread.
fn weights_in(
    s: &zenoh::Session,
    run: &str,
    newest: &Mutex<Option<Vec<u8>>>,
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
    if newest.lock().is_ok_and(|n| n.is_some()) {
        let _ = waker.wake();
    }
    while !stop.load(Ordering::Relaxed) {
        let Ok(Some(sample)) = sub.recv_timeout(POLL) else {
            continue;
        };
        if let Ok(mut n) = newest.lock() {
            *n = Some(sample.payload().to_bytes().into_owned());
        }
        if let Err(e) = waker.wake() {
            tracing::error!("waking the relay: {e}");
        }
    }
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
