//! `orchestrator join`: brings K actors on this host into a run whose learner is on another.
//!
//! On this host, join stands where the run's orchestrator stands on the learner's host: it
//! creates the run's iceoryx2 services, spawns and supervises the actors (restarts with backoff,
//! as there), and bridges them to the learner's host over Zenoh ([`transport::net::Uplink`]):
//! their chunks out, the newest weights in, and each control request forwarded to the run's
//! orchestrator, which alone decides membership, leases and the KL stop. Join adds its host's
//! name to its actors' Hellos. An actor that stops is reported with a Leave, so its seat frees at
//! once; Ctrl-C stops the actors and leaves. Exit codes: 0 the run ended or join was stopped,
//! 2 bad arguments or refused (token, run id, TLS), 3 failed (the run did not answer for
//! `--patience`, every actor was given up, or the bridge to the run kept failing).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use protocol::config::PpoConfig;
use protocol::wire::{Request, Response, Role};
use transport::net::{Credentials, Endpoint, Uplink};
use transport::{ControlServer, Incoming, Notify, OrchestratorPorts, TransportError, Wake};

use crate::exit::{Failure, failed, usage};
use crate::run::supervise::{
    CRASH_WINDOW, Event, Exit, Launch, MAX_RESTARTS, Policy, Restart, STOP_GRACE, Supervisor,
};

#[derive(Args, Debug)]
pub struct JoinArgs {
    /// The learner host's listener, as `up --listen` printed it: tls/HOST:PORT (or tcp/HOST:PORT
    /// when the run listens on plain TCP).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: String,
    /// The run's id; checked against the credentials' [default: the credentials' run].
    #[arg(long, value_name = "ID")]
    pub run: Option<String>,
    /// A copy of the run dir's remote/credentials.toml, or of the one `orchestrator credentials`
    /// made (the run id and token and this side's TLS certificate); keep it owner-only.
    #[arg(long, value_name = "FILE")]
    pub credentials: PathBuf,
    /// Actors to run on this host.
    #[arg(long, value_name = "K", default_value_t = 1)]
    pub actors: u32,
    /// Give the actors indices I, I+1, … (seeds follow indices: with `up --actors N
    /// --remote-actors K`, `--index-base N` makes the run the same as N+K actors on one host)
    /// [default: the run assigns free ones].
    #[arg(long, value_name = "I")]
    pub index_base: Option<u32>,
    /// This host's name in the run's metrics [default: the host name].
    #[arg(long, value_name = "NAME")]
    pub host: Option<String>,
    /// Where the actors' logs go [default: $TMPDIR/ppo-join-<run>].
    #[arg(long, value_name = "DIR")]
    pub logs: Option<PathBuf>,
    #[command(flatten)]
    pub assets: actor::cli::Assets,
    /// Keep FILE while this host is in the run (its link answers and one of its actors is a
    /// member), removed otherwise: a readiness check (`orchestrator ready FILE`, a Kubernetes
    /// exec probe in an image without a shell).
    #[arg(long, value_name = "FILE")]
    pub ready_file: Option<PathBuf>,
    /// How long join keeps trying while the run does not answer (the link is cut, or the
    /// learner's host is gone) before it stops its actors and exits 3; within it, a link that
    /// comes back brings the actors in again.
    #[arg(long, value_name = "SECONDS", default_value_t = 600.0)]
    pub patience: f64,
}

/// What join knows of one of this host's actors beside its process (the [`Supervisor`]'s).
struct LocalSeat {
    /// The index it asks for (`--index-base`), or None: the run assigns one.
    index: Option<u32>,
    /// The instance the run welcomed, while it lives (for its Leave).
    instance: Option<u64>,
    /// The run refused its Hello (its index is still held by a predecessor whose lease has not
    /// run out), or its Hello went unanswered: restart it later without counting a crash.
    refused: bool,
    /// The run evicted it while it lived (it lost sight of it: a cut link, a stalled host):
    /// restart it at once without counting a crash.
    evicted_by_run: bool,
    /// Its last request (a sign of life): one silent for a lease is killed and restarted, as
    /// the orchestrator does with its own children.
    last_seen: Instant,
}

/// Actor `k` of this host: `--index I` when it asks for one, its log in join's logs folder.
fn launch(logs: &Path, k: u32, index: Option<u32>) -> Launch {
    Launch {
        bin: "actor",
        args: index.map_or_else(Vec::new, |i| vec!["--index".into(), i.to_string()]),
        log: logs.join(format!("actor-{k}.log")),
    }
}

/// The arguments checked: the endpoint, this host's name and the credentials for `--run`.
fn check(args: &JoinArgs) -> Result<(Endpoint, String, Credentials), Failure> {
    let endpoint = Endpoint::parse(&args.connect).map_err(|e| usage(anyhow::anyhow!(e)))?;
    let host = args.host.clone().unwrap_or_else(crate::remote::hostname);
    if !crate::remote::valid_host(&host) {
        return Err(usage(anyhow::anyhow!(
            "--host {host:?}: use 1–64 letters, digits, '.', '-' or '_'"
        )));
    }
    if args.actors == 0 {
        return Err(usage(anyhow::anyhow!("--actors must be ≥ 1")));
    }
    if let Some(dir) = args.ready_file.as_ref().and_then(|f| f.parent())
        && !dir.as_os_str().is_empty()
        && !dir.is_dir()
    {
        return Err(usage(anyhow::anyhow!(
            "--ready-file: folder {} does not exist",
            dir.display()
        )));
    }
    if !(args.patience.is_finite() && args.patience > 0.0) {
        return Err(usage(anyhow::anyhow!(
            "--patience must be a positive number of seconds"
        )));
    }
    let path = &args.credentials;
    let text = std::fs::read_to_string(path).map_err(|e| {
        usage(anyhow::anyhow!(
            "cannot read the credentials {}: {e}",
            path.display()
        ))
    })?;
    let credentials = Credentials::from_toml(&text)
        .map_err(|e| usage(anyhow::anyhow!("{}: {e}", path.display())))?;
    if let Some(run) = args.run.as_ref().filter(|r| **r != credentials.run) {
        return Err(usage(anyhow::anyhow!(
            "{} holds the credentials of run '{}', not of --run {run}",
            path.display(),
            credentials.run,
        )));
    }
    Ok((endpoint, host, credentials))
}

pub fn run(args: &JoinArgs) -> Result<(), Failure> {
    let (endpoint, host, credentials) = check(args)?;
    let (uplink, spec, config) = connect(&endpoint, &credentials, &host)?;
    let layout = transport::run_layout(&config, spec.obs_dim as usize, spec.act_dim as usize)
        .map_err(|e| failed(anyhow::anyhow!(e)))?;
    let _ = transport::cleanup_stale();
    let ports = OrchestratorPorts::create(&credentials.run, &transport::Limits::of(&config, &layout))
        .map_err(|e| match e {
            TransportError::RunExists { .. } => usage(anyhow::anyhow!(
                "run '{}' is live on this host: join brings actors from other hosts; on the learner's host use `orchestrator attach`",
                credentials.run
            )),
            e => failed(e),
        })?;
    let relay = uplink.relay(config.relay_every()).map_err(failed)?;
    let logs = args
        .logs
        .clone()
        .unwrap_or_else(|| std::env::temp_dir().join(format!("ppo-join-{}", credentials.run)));
    std::fs::create_dir_all(&logs)
        .with_context(|| format!("creating {}", logs.display()))
        .map_err(usage)?;
    let task_run_dir = fetch_task(&uplink, &credentials, &config, &logs)?;
    println!(
        "joined run {} at {endpoint} as host {host}: {} actor(s), logs in {}",
        credentials.run,
        args.actors,
        logs.display()
    );
    let bins = crate::run::supervise::bins().map_err(failed)?;
    let mut join = Join {
        args,
        run: credentials.run.clone(),
        children: Supervisor::new(bins, &credentials.run, &credentials.token),
        uplink,
        host,
        lease: config.lease(),
        seats: Vec::new(),
        logs,
        run_stopping: false,
        lost: false,
        stopping: None,
        unanswered_since: None,
        task_run_dir,
        relay,
        broken: None,
        ready: false,
    };
    // One left by a join that died is not this one's.
    join.ready_file(false);
    for k in 0..args.actors {
        let index = args.index_base.map(|b| b + k);
        join.seats.push(LocalSeat {
            index,
            instance: None,
            refused: false,
            evicted_by_run: false,
            last_seen: Instant::now(),
        });
        if let Err(e) = join.children.start(k, &launch(&join.logs, k, index)) {
            tracing::error!("starting actor {k}: {e:#}");
            join.children.retry_later(k);
        }
    }
    join.serve(&ports)
}

/// A run whose task is a file sends its bundle (task file and model files): it is checked
/// against its hashes and kept under `logs`/run/task, the run dir this host's actors are given.
fn fetch_task(
    uplink: &Uplink,
    c: &Credentials,
    config: &PpoConfig,
    logs: &Path,
) -> Result<Option<PathBuf>, Failure> {
    if !actor::task::is_task_file(&config.task) {
        return Ok(None);
    }
    let bytes = uplink
        .task_bundle(&c.token, Duration::from_secs(60))
        .map_err(failed)?;
    let run_dir = logs.join("run");
    let dir = protocol::run_dir::RunDir::new(&run_dir).task();
    let _ = std::fs::remove_dir_all(&dir);
    let manifest = protocol::task_bundle::unpack_into(&bytes, &dir)
        .map_err(|e| failed(anyhow::anyhow!("the run's task bundle: {e}")))?;
    println!(
        "task {} ({} files, hash {}) received into {}",
        manifest.task,
        manifest.files.len(),
        protocol::task_bundle::short(&manifest.hash),
        dir.display()
    );
    Ok(Some(run_dir))
}

/// The link to the run and the run's configuration. The link's lease follows the run's
/// ([`transport::net::link_lease`]), known only once the run answers: a run whose lease is not
/// the default one is connected to again with it.
fn connect(
    endpoint: &Endpoint,
    credentials: &Credentials,
    host: &str,
) -> Result<(Uplink, protocol::wire::RunSpec, PpoConfig), Failure> {
    let mut lease_s = PpoConfig::default().lease_s;
    loop {
        let uplink = Uplink::connect(endpoint, credentials, lease_s).map_err(usage)?;
        let spec = hello(&uplink, credentials, host)?;
        let config = PpoConfig::from_toml(&spec.config_toml)
            .context("the run's configuration")
            .map_err(failed)?;
        if config.lease_s == lease_s {
            return Ok((uplink, spec, config));
        }
        lease_s = config.lease_s;
    }
}

/// Join's own Hello: checks the token and run, and fetches the run's spec.
fn hello(uplink: &Uplink, c: &Credentials, host: &str) -> Result<protocol::wire::RunSpec, Failure> {
    let instance = protocol::wire::instance_id("join");
    let hello = Request::hello(c.token.clone(), Role::Attacher, instance, Some(host.into()));
    match uplink.request(&hello, Duration::from_secs(20)) {
        Ok(Response::Welcome { spec, .. }) => Ok(spec),
        Ok(Response::Refused { reason }) => Err(usage(anyhow::anyhow!(
            "the run refused this host: {reason}"
        ))),
        Ok(other) => Err(failed(anyhow::anyhow!(
            "unexpected answer to hello: {other:?}"
        ))),
        Err(e @ TransportError::NoRemoteRun { .. }) => Err(usage(e)),
        Err(e) => Err(failed(e)),
    }
}

struct Join<'a> {
    args: &'a JoinArgs,
    /// The run's id (the credentials').
    run: String,
    children: Supervisor<u32>,
    seats: Vec<LocalSeat>,
    uplink: Uplink,
    host: String,
    logs: PathBuf,
    lease: Duration,
    /// The run said it is stopping (a lease or ack with `stop`).
    run_stopping: bool,
    /// The run stopped answering.
    lost: bool,
    /// Join itself is stopping: since when.
    stopping: Option<Instant>,
    /// Since when forwarded requests have gone unanswered (None: the last one was answered).
    unanswered_since: Option<Instant>,
    /// Where this host keeps the run's task bundle (a task file's run): the actors' run dir.
    task_run_dir: Option<PathBuf>,
    /// The bridge of this host's chunks and weights, watched by the loop.
    relay: transport::net::Relay,
    /// Why the bridge failed for good (its actors are then stopped, and join exits 3).
    broken: Option<String>,
    /// Whether `--ready-file` is there now.
    ready: bool,
}

/// A forwarded request's answer, by request id.
type Answer = (u64, Result<Response, TransportError>);

/// Where forwarding threads deliver answers; each delivery wakes the control loop.
#[derive(Clone)]
struct Answers {
    tx: mpsc::Sender<Answer>,
    wake: mpsc::Sender<()>,
}

impl Answers {
    /// The channel, and a thread that turns each delivery into a wake-up of the loop's WaitSet
    /// (iceoryx2 ports stay on the thread that made them); it ends when the last sender goes.
    fn new(run: &str) -> (Answers, mpsc::Receiver<Answer>) {
        let (tx, rx) = mpsc::channel();
        let (wake, woken) = mpsc::channel::<()>();
        let run = run.to_string();
        std::thread::spawn(move || match transport::iox::Waker::orchestrator(&run) {
            Ok(waker) => {
                while woken.recv().is_ok() {
                    let _ = waker.wake();
                }
            }
            // Answers are then picked up at the loop's next timeout.
            Err(e) => tracing::warn!("no wake-ups for forwarded answers: {e}"),
        });
        (Answers { tx, wake }, rx)
    }

    fn deliver(&self, answer: Answer) {
        let _ = self.tx.send(answer);
        let _ = self.wake.send(());
    }
}

/// Sends `req` to the run on a thread of its own; the answer arrives in `answers` under `id`.
/// A heartbeat waits half a lease, so that join can answer it itself before the actor gives up
/// ([`held`]); anything else a lease (a run answers in milliseconds; longer is a cut link).
fn forward(uplink: &Uplink, lease: Duration, id: u64, req: Request, answers: &Answers) {
    let timeout = match req {
        Request::Heartbeat { .. } => lease / 2,
        _ => lease,
    };
    let uplink = uplink.clone();
    let answers = answers.clone();
    std::thread::spawn(move || answers.deliver((id, uplink.request(&req, timeout))));
}

/// Join's side of the restart loop: an exit is reported to the run with a Leave, so the seat
/// frees at once instead of at its lease's end.
struct JoinPolicy<'a> {
    seats: &'a mut [LocalSeat],
    uplink: &'a Uplink,
    answers: &'a Answers,
    logs: &'a Path,
    lease: Duration,
    ending: bool,
}

impl Policy<u32> for JoinPolicy<'_> {
    fn exited(&mut self, k: u32, _exit: &Exit) -> Restart {
        let seat = &mut self.seats[k as usize];
        if let Some(instance) = seat.instance.take() {
            // Answered to nobody.
            let leave = Request::Leave { instance };
            forward(self.uplink, self.lease, u64::MAX, leave, self.answers);
        }
        if self.ending {
            Restart::Never
        } else if std::mem::take(&mut seat.refused) {
            Restart::After(self.lease / 2)
        } else if std::mem::take(&mut seat.evicted_by_run) {
            tracing::info!(
                "actor {k} was evicted by the run (it lost sight of it); starting it again"
            );
            Restart::After(Duration::ZERO)
        } else {
            Restart::Backoff
        }
    }

    fn relaunch(&self, k: u32) -> Launch {
        launch(self.logs, k, self.seats[k as usize].index)
    }
}

impl Join<'_> {
    /// The loop: forward requests, supervise, stop in order.
    fn serve(&mut self, ports: &OrchestratorPorts) -> Result<(), Failure> {
        let (answers, rx) = Answers::new(&self.run);
        let mut pending: HashMap<u64, (transport::IncomingRequest<'_>, Request)> = HashMap::new();
        let mut next_id = 0u64;
        let mut last_tick = Instant::now();
        let mut last_revive = Instant::now();
        loop {
            let wake = ports.wait(Duration::from_millis(100)).map_err(failed)?;
            if last_tick.elapsed() > self.lease / 2 {
                // Join itself stood still (SIGSTOP, a starved machine): its actors' silence
                // was not theirs.
                for seat in &mut self.seats {
                    seat.last_seen = Instant::now();
                }
            }
            last_tick = Instant::now();
            let signalled = wake == Wake::Terminate || transport::stop::requested();
            if signalled && self.stopping.is_none() {
                println!("join: stopping this host's actors");
                self.stop_actors(libc::SIGTERM);
            }
            while let Some(incoming) = ports.next_request().map_err(failed)? {
                let Some(req) = incoming.request() else {
                    let _ = incoming.respond(
                        &Response::Refused {
                            reason: "undecodable request (another build?)".into(),
                        },
                        Notify::Actors,
                    );
                    continue;
                };
                self.saw(&req);
                let req = self.outgoing(req);
                next_id += 1;
                forward(&self.uplink, self.lease, next_id, req.clone(), &answers);
                pending.insert(next_id, (incoming, req));
            }
            while let Ok((id, answer)) = rx.try_recv() {
                let Some((incoming, req)) = pending.remove(&id) else {
                    continue;
                };
                let resp = match answer {
                    Ok(resp) => {
                        self.answered();
                        self.incoming(&req, resp)
                    }
                    Err(e) => {
                        self.unanswered(&e);
                        self.held(&req)
                    }
                };
                if let Err(e) = incoming.respond(&resp, Notify::Actors) {
                    tracing::warn!("answering a local actor: {e}");
                }
            }
            // An actor waiting for an answer join holds is not silent.
            for (_, req) in pending.values() {
                self.saw(req);
            }
            if last_revive.elapsed() > Duration::from_secs(1) {
                self.revive_relay();
                self.children
                    .bound_logs(crate::run::supervise::LOG_CAP_BYTES);
                last_revive = Instant::now();
            }
            self.supervise(&answers);
            self.mark_ready();
            if let Some(outcome) = self.finished() {
                self.leave_all();
                self.ready_file(false);
                return outcome;
            }
        }
    }

    /// A request is a sign of life of the actor it names.
    fn saw(&mut self, req: &Request) {
        let now = Instant::now();
        for (k, seat) in self.seats.iter_mut().enumerate() {
            let sender = match req {
                Request::Hello { pid, .. } => self.children.key_of(*pid) == Some(k as u32),
                Request::Heartbeat { instance } => seat.instance == Some(*instance),
                _ => false,
            };
            if sender {
                seat.last_seen = now;
            }
        }
    }

    /// A bridge thread that died is started again; one that keeps dying stops this host's
    /// actors (join then exits 3): they would collect for nobody.
    fn revive_relay(&mut self) {
        if self.broken.is_some() {
            return;
        }
        match self.relay.revive() {
            Ok(revived) => {
                for thread in revived {
                    tracing::error!("a bridge thread died, started again: {thread}");
                }
            }
            Err(e) => {
                tracing::error!("the bridge to the run failed: {e}; stopping this host's actors");
                self.broken = Some(e.to_string());
                if self.stopping.is_none() {
                    self.stop_actors(libc::SIGTERM);
                }
            }
        }
    }

    /// The run answered: a link that was down is up again.
    fn answered(&mut self) {
        if let Some(since) = self.unanswered_since.take() {
            println!(
                "join: the run answers again after {:.1} s",
                since.elapsed().as_secs_f64()
            );
        }
    }

    /// A request the run did not answer: from the first, the link counts as down.
    fn unanswered(&mut self, e: &TransportError) {
        if self.unanswered_since.is_none() {
            self.unanswered_since = Some(Instant::now());
            println!(
                "join: the run does not answer ({e}); this host's actors wait for it (at most --patience {} s)",
                self.args.patience
            );
        }
    }

    /// Join's own answer to a request the run did not answer, so the actor waits for the link
    /// rather than giving up on it: a heartbeat's lease is held (the actor, short of new
    /// weights, idles); a Hello is refused, and the actor is started again after half a lease
    /// without counting a crash. Once the link is back, the run's own answer decides (an actor
    /// evicted meanwhile is told so, and comes back as a new instance).
    fn held(&mut self, req: &Request) -> Response {
        match req {
            Request::Heartbeat { .. } => Response::Lease {
                members: Vec::new(),
                stop: false,
            },
            _ => {
                if let Request::Hello { pid, .. } = req
                    && let Some(k) = self.children.key_of(*pid)
                {
                    self.seats[k as usize].refused = true;
                }
                Response::Refused {
                    reason: format!(
                        "the run at {} did not answer; join starts this actor again",
                        self.args.connect
                    ),
                }
            }
        }
    }

    /// A local request on its way out: join's host goes into Hellos.
    fn outgoing(&self, mut req: Request) -> Request {
        if let Request::Hello { host, .. } = &mut req {
            *host = Some(self.host.clone());
        }
        req
    }

    /// An answer on its way in: note what join needs from it (welcomes, refusals, the run
    /// stopping) and give the actor this host's model files.
    fn incoming(&mut self, req: &Request, mut resp: Response) -> Response {
        let stop = matches!(
            resp,
            Response::Lease { stop: true, .. } | Response::Ack { stop: true, .. }
        );
        self.run_stopping |= stop;
        if let (Request::Heartbeat { instance }, Response::Evicted { .. }) = (req, &resp)
            && let Some(seat) = self
                .seats
                .iter_mut()
                .find(|s| s.instance == Some(*instance))
        {
            seat.instance = None;
            seat.evicted_by_run = true;
        }
        let Request::Hello {
            role: Role::Actor { .. },
            pid,
            instance,
            ..
        } = req
        else {
            return resp;
        };
        let k = self.children.key_of(*pid);
        match &mut resp {
            Response::Welcome { spec, .. } => {
                if let Some(k) = k {
                    self.seats[k as usize].instance = Some(*instance);
                    if let Some(slot) = self.children.get_mut(k) {
                        slot.joined = true;
                    }
                }
                spec.assets = self
                    .args
                    .assets
                    .dir
                    .as_ref()
                    .map(|p| p.display().to_string());
                // The actors' run dir is this host's (a task file's bundle, else none): the
                // learner's path names nothing here, or on a shared filesystem the learner's own
                // files, where a joined actor must not keep episodes no resumed run continues.
                let dir = self.task_run_dir.clone();
                spec.run_dir = dir
                    .unwrap_or_else(|| self.logs.join("run"))
                    .display()
                    .to_string();
            }
            Response::Refused { reason } => {
                if let Some(k) = k {
                    self.seats[k as usize].refused = true;
                }
                tracing::warn!("the run refused an actor of this host: {reason}");
            }
            _ => {}
        }
        resp
    }

    /// Kills actors silent for a lease, then one pass of the restart loop: exited actors are
    /// reported with a Leave and restarted unless join or the run is stopping.
    fn supervise(&mut self, answers: &Answers) {
        for (k, slot) in self.children.slots_mut() {
            let seat = &self.seats[k as usize];
            let silent = seat.last_seen.elapsed() > self.lease;
            if seat.instance.is_some() && slot.alive() && !slot.evicted && silent {
                tracing::warn!(
                    "actor {k} showed no sign of life for {:?}; killing it",
                    self.lease
                );
                slot.evict();
            }
        }
        let ending = self.stopping.is_some() || self.run_stopping;
        let mut policy = JoinPolicy {
            seats: &mut self.seats,
            uplink: &self.uplink,
            answers,
            logs: &self.logs,
            lease: self.lease,
            ending,
        };
        for event in self.children.tick(ending, &mut policy) {
            match event {
                Event::Restarting { key, why } => {
                    tracing::warn!("actor {key} {why}; restarting it")
                }
                Event::Waiting { after, .. } if after.is_zero() => {}
                Event::Waiting { key, after } => {
                    tracing::info!("actor {key} is started again in {after:?}")
                }
                Event::Stopped { .. } => {}
                Event::GaveUp { key, why, said } => tracing::error!(
                    "actor {key} {why} and restarted {MAX_RESTARTS} times within {CRASH_WINDOW:?}; giving up on it (see {}); its log ends: {said}",
                    self.logs.join(format!("actor-{key}.log")).display()
                ),
                Event::CannotGoOn { key, why } => {
                    tracing::error!("actor {key} cannot go on, and a restart would not help: {why}")
                }
                Event::SpawnFailed { key, error } => {
                    tracing::error!("restarting actor {key}: {error:#}")
                }
            }
        }
        if let Some(since) = self.stopping
            && since.elapsed() > STOP_GRACE
            && self.children.any_alive()
        {
            tracing::warn!("actors did not stop within {STOP_GRACE:?}; killing them");
            self.children.signal_all(libc::SIGKILL);
        }
    }

    /// `--ready-file` follows whether this host is in the run: the link answers, join is not
    /// stopping, and one of its actors is a member.
    fn mark_ready(&mut self) {
        let ready = self.unanswered_since.is_none()
            && self.stopping.is_none()
            && !self.run_stopping
            && self.seats.iter().any(|s| s.instance.is_some());
        if ready != self.ready {
            self.ready_file(ready);
        }
    }

    fn ready_file(&mut self, ready: bool) {
        self.ready = ready;
        let Some(path) = &self.args.ready_file else {
            return;
        };
        let result = if ready {
            let text = format!("joined run {} as host {}\n", self.run, self.host);
            protocol::file::write_atomic(path, text.as_bytes())
                .with_context(|| format!("writing {}", path.display()))
        } else {
            match std::fs::remove_file(path) {
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
                r => r.with_context(|| format!("removing {}", path.display())),
            }
        };
        if let Err(e) = result {
            tracing::warn!("--ready-file: {e:#}");
        }
    }

    fn stop_actors(&mut self, signal: i32) {
        self.stopping = Some(Instant::now());
        self.children.signal_all(signal);
    }

    /// Join is done when its actors have exited after a stop, the run's end, or giving up; or
    /// when the run has not answered for `--patience`.
    fn finished(&mut self) -> Option<Result<(), Failure>> {
        if self.children.any_pending() {
            let limit = Duration::from_secs_f64(self.args.patience);
            if let Some(since) = self.unanswered_since
                && since.elapsed() > limit
                && self.stopping.is_none()
            {
                tracing::error!(
                    "the run has not answered for {limit:?}; stopping this host's actors"
                );
                self.stop_actors(libc::SIGTERM);
                self.lost = true;
            }
            return None;
        }
        Some(if let Some(why) = &self.broken {
            Err(failed(anyhow::anyhow!(
                "the bridge to the run failed ({why}); this host's actors were stopped"
            )))
        } else if self.lost {
            Err(failed(anyhow::anyhow!(
                "the run stopped answering at {}; is it still going?",
                self.args.connect
            )))
        } else if self.stopping.is_some() && !self.run_stopping {
            println!("join: stopped; this host's actors left the run");
            Ok(())
        } else if self.run_stopping {
            println!("join: the run ended");
            Ok(())
        } else {
            Err(failed(anyhow::anyhow!(
                "every actor of this host was given up; see {}",
                self.logs.display()
            )))
        })
    }

    /// Tells the run that actors whose exit it has not heard of are gone.
    fn leave_all(&mut self) {
        for s in &mut self.seats {
            if let Some(instance) = s.instance.take() {
                let _ = self
                    .uplink
                    .request(&Request::Leave { instance }, Duration::from_secs(2));
            }
        }
    }
}
