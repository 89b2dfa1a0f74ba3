//! `mtdp_node`: the ROS 2 node serving an MTDP / MUDP / Diffusion Policy checkpoint.
//!
//! `mtdp_node --ros-args --params-file config/<file>.yaml [-p name:=value] [-r __ns:=/ns]
//! [-r __node:=name] [-r /from:=/to]`; `ROS_DOMAIN_ID` selects the domain,
//! `ROS_LOCALHOST_ONLY=1` (or `ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`) keeps DDS on loopback.
//! Exit status 2 with one line on stderr naming the argument, file or parameter when the
//! configuration or the checkpoint is bad; 1 for other start-up failures.

use std::process::ExitCode;

use anyhow::Context as _;
use mtdp::policy::Policy;
use mtdp::ros::args::parse_args;
use mtdp::ros::node::{make_context, start, Loader, ObsLayout};

#[path = "shared/env.rs"]
mod env;
use mtdp::ros::params::{self, NodeParams};
use mtdp::ros::policy_predictor::PolicyPredictor;

fn config_error(msg: impl std::fmt::Display) -> ExitCode {
    eprintln!("mtdp_node: {msg}");
    ExitCode::from(2)
}

const USAGE: &str = "\
usage: mtdp_node --ros-args --params-file config/<file>.yaml [-p name:=value] [-r __ns:=/ns]
                 [-r __node:=name] [-r /from:=/to]
       mtdp_node --params-table   (the parameters as a Markdown table)
environment: ROS_DOMAIN_ID (domain), ROS_LOCALHOST_ONLY=1 (loopback DDS), MTDP_LOG (log filter),
             MTDP_THREADS / MTDP_WEIGHTS (fast-path defaults), MTDP_FAST=0 (candle path)
exit status: 2 with one line naming the bad argument, file or parameter; 1 other start-up failures";

fn main() -> ExitCode {
    let args = match env::args() {
        Ok(a) => a,
        Err(e) => return config_error(e),
    };
    if args.first().map(String::as_str) == Some("--params-table") {
        // the README's parameter table
        print!("{}", params::markdown_table());
        return ExitCode::SUCCESS;
    }
    if args
        .iter()
        .take_while(|a| *a != "--ros-args")
        .any(|a| a == "-h" || a == "--help")
    {
        println!(
            "{USAGE}\nparameters (config/*.yaml, -p name:=value; [dynamic]: ros2 param set):\n{}",
            params::help_text()
        );
        return ExitCode::SUCCESS;
    }
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("MTDP_LOG").unwrap_or_else(|_| {
                tracing_subscriber::EnvFilter::new(
                    // the node's own log lines come through ros2_client's rosout
                    "info,rustdds=error,ros2_client=error,ros2_client::rosout=info,\
                     cdr_encoding=error",
                )
            }),
        )
        .init();
    let ros = match parse_args(args) {
        Ok(a) => a,
        Err(e) => return config_error(e),
    };
    let (name, ns) = ros.node_identity("mtdp_node");
    let fqn = format!("{}/{name}", ns.trim_end_matches('/'));
    let raw = match ros.parameters(&fqn) {
        Ok(r) => r,
        Err(e) => return config_error(e),
    };
    for k in raw.keys().filter(|k| params::doc(k).is_none()) {
        tracing::warn!("ignoring unknown parameter `{k}`");
    }
    let mut params = match NodeParams::from_raw(&raw) {
        Ok(p) => p,
        Err(e) => return config_error(e),
    };
    if !params.checkpoint.is_file() {
        return config_error(format!(
            "parameter `checkpoint`: {}: no such file",
            params.checkpoint.display()
        ));
    }
    let fast = match env::fast_options() {
        Ok(mut o) => {
            o.weights = params.weights.unwrap_or(o.weights);
            o.threads = params.threads.unwrap_or(o.threads);
            o
        }
        Err(e) => return config_error(e),
    };
    let keep_reference = params.keep_reference_network;
    let load = move |path: &std::path::Path| -> mtdp::Result<Policy> {
        let mut policy = Policy::load_with(path, Some(fast))?;
        if !keep_reference && policy.fast_model().is_some() {
            // the node predicts one chunk at a time: hold the weights once (the fast copy)
            if let Err(e) = policy.release_reference_network() {
                tracing::warn!("keeping the candle network: {e}");
            }
        }
        Ok(policy)
    };
    // read once at start: the checkpoint's layout fixes the topics; bad checkpoints fail here
    let policy = match load(&params.checkpoint) {
        Ok(p) => p,
        Err(e) => return config_error(format!("checkpoint {}: {e}", params.checkpoint.display())),
    };
    let cfg = policy.config().clone();
    tracing::info!(
        "checkpoint {}: {}{} ({}), {} cameras + {} proprio values, horizon {}, {} obs steps",
        params.checkpoint.display(),
        cfg.model.family(),
        cfg.model
            .variant()
            .map(|v| format!(" {v}"))
            .unwrap_or_default(),
        cfg.task,
        cfg.obs.cameras.len(),
        cfg.obs.low_dim_total(),
        cfg.horizon,
        cfg.n_obs_steps,
    );
    let sampler = match params.resolve(&cfg) {
        Ok(s) => s,
        Err(e) => return config_error(e),
    };
    let domain = match env::domain_id() {
        Ok(d) => d,
        Err(e) => return config_error(e),
    };
    let ctx = match make_context(domain, env::localhost_only()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("mtdp_node: {e:#}");
            return ExitCode::from(1);
        }
    };
    let live = params.live(sampler);
    let layout = ObsLayout::from_config(&cfg);
    // configure (lifecycle) builds the predictor: from the policy read at start the first time
    // with autostart, else by reading the checkpoint again; cleanup drops it
    let mut first = params.autostart.then_some(policy);
    let (path, want) = (params.checkpoint.clone(), layout.clone());
    let loader: Loader = Box::new(move || {
        let policy = match first.take() {
            Some(p) => p,
            None => load(&path).with_context(|| format!("checkpoint {}", path.display()))?,
        };
        if ObsLayout::from_config(policy.config()) != want {
            anyhow::bail!(
                "checkpoint {} changed since the node started (other cameras, dimensions or \
                 horizon): restart the node",
                path.display()
            );
        }
        Ok(Box::new(PolicyPredictor::new(policy)))
    });
    let node = match start(&ctx, &ros, &params, live, &layout, loader) {
        Ok(n) => n,
        Err(e) => {
            eprintln!("mtdp_node: {e:#}");
            return ExitCode::from(1);
        }
    };
    let (tx, rx) = std::sync::mpsc::channel();
    if let Err(e) = ctrlc::set_handler(move || {
        let _ = tx.send(());
    }) {
        tracing::warn!("no Ctrl-C handler: {e}");
    }
    // until Ctrl-C / SIGTERM, or the lifecycle's shutdown transition
    while rx.recv_timeout(std::time::Duration::from_millis(100))
        == Err(std::sync::mpsc::RecvTimeoutError::Timeout)
    {
        if node.state() == mtdp::ros::lifecycle::Primary::Finalized {
            break;
        }
    }
    tracing::info!("{}: shutting down", node.fqn);
    node.shutdown();
    ExitCode::SUCCESS
}
