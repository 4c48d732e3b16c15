//! `orchestrator attach` (more actors for a live run on this host, supervised by its
//! orchestrator) and `orchestrator clean` (what dead processes left in shared memory).
//!
//! A client of the run's control service like any other: it reaches no process's internals.

use std::path::PathBuf;

use clap::Args;
use protocol::wire::{Request, Response, Role};
use transport::Control;

use crate::exit::{Failure, error, usage};

#[derive(Args, Debug)]
pub struct AttachArgs {
    /// The live run's id (printed by `up`, and in its run dir's run.json).
    #[arg(long)]
    pub run: String,
    /// How many actors to add.
    #[arg(long, value_name = "K", default_value_t = 1)]
    pub actors: u32,
    /// The run token [default: $PPO_RUN_TOKEN, else runs/<ID>/token]; `up` writes it into the
    /// run dir (owner-only) and prints where.
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
}

/// The run's answer, when it is not the one asked for.
fn unexpected(answer: Response) -> Failure {
    match answer {
        Response::Refused { reason } => usage(anyhow::anyhow!("the run refused: {reason}")),
        other => error(anyhow::anyhow!("unexpected answer: {other:?}")),
    }
}

pub fn attach(args: &AttachArgs) -> Result<(), Failure> {
    if args.actors == 0 {
        return Err(usage(anyhow::anyhow!("--actors must be ≥ 1")));
    }
    let ports = transport::ClientPorts::open(&args.run, transport::Side::Client).map_err(usage)?;
    let token = protocol::token::find(args.token_file.as_deref(), &args.run)
        .map_err(|e| usage(anyhow::anyhow!(e)))?;
    let instance = protocol::wire::instance_id("attach");
    let hello = Request::hello(token.clone(), Role::Attacher, instance, None);
    match ports
        .request(&hello, transport::CONTROL_TIMEOUT)
        .map_err(error)?
    {
        Response::Welcome { .. } => {}
        other => return Err(unexpected(other)),
    }
    let req = Request::Attach {
        token,
        actors: args.actors,
    };
    match ports
        .request(&req, transport::CONTROL_TIMEOUT)
        .map_err(error)?
    {
        Response::Attached { indices } => {
            println!("attached actors {indices:?} to run {}", args.run);
            Ok(())
        }
        other => Err(unexpected(other)),
    }
}

pub fn clean() -> Result<(), Failure> {
    let c = transport::cleanup_stale_nodes().map_err(error)?;
    println!(
        "removed the stale resources of {} dead iceoryx2 node(s)",
        c.removed
    );
    let left = c.not_removed + c.undefined + c.unlisted;
    if left > 0 {
        println!(
            "left {left} node(s) iceoryx2 cannot remove ({} dead but failing: {}; {} undefined; {} not listed at all): a process killed while iceoryx2 created its node leaves a few incomplete files in {}; they hold no shared memory, and can be deleted by hand when no run is live on this machine",
            c.not_removed,
            c.not_removed_why.as_deref().unwrap_or("-"),
            c.undefined,
            c.unlisted,
            transport::iox::NODES_DIR
        );
    }
    if c.inaccessible > 0 {
        println!(
            "left {} node(s) of processes this user may not inspect (another user's runs)",
            c.inaccessible
        );
    }
    Ok(())
}
