//! Fuzzing on stable Rust (issue 14): a mutation fuzzer over every parser of outside input
//! (CDR messages, checkpoints, diffusion_policy `.ckpt` files, the command line, parameter
//! files). The harness and the targets live in `tests/fuzz_common/` (shared with
//! `tests/fuzz_smoke.rs`, which runs 10 000 inputs per target in `cargo test`).
//!
//! ```text
//! cargo run --release -p mtdp_node --example fuzz -- --iters 1000000 [--target NAME]... [--seed S]
//!     [--out runs/fuzz] [--list]
//! cargo run --release -p mtdp_node --example fuzz -- --target NAME --replay runs/fuzz/NAME/crash-1.bin
//! ```
//!
//! Without `--release` (the dev profile: dependencies at opt-level 3, this crate at 1) the run
//! is slower for the small targets but keeps overflow checks on, in this crate and in every
//! dependency, so arithmetic overflows count as panics too; the heavy targets (`ckpt_*`) run at
//! about the same speed in both.
//!
//! Prints one line per target (`target=<name> inputs=<n> panics=<n> max_input_ms=<x>
//! peak_rss_mib=<y> ...`; the peak RSS is reset before each target) and exits with status 1
//! when any target panicked, hung (an input over 1 s) or requested more than 1 GiB in one
//! allocation. Failing inputs are saved under `<out>/<target>/`, and so is the slowest input
//! (`slowest-0.bin`).

#[path = "../tests/fuzz_common/mod.rs"]
mod fuzz_common;

use std::path::PathBuf;
use std::process::ExitCode;

use fuzz_common::{run_target, targets, RunOptions};

const USAGE: &str = "usage: fuzz [--iters N] [--target NAME]... [--seed S] [--out DIR] [--list]
       fuzz --target NAME --replay FILE...   (runs saved inputs once each, reports each)";

fn main() -> ExitCode {
    let mut iters: u64 = 10_000;
    let mut seed: u64 = 0;
    let mut out = PathBuf::from("runs/fuzz");
    let mut names: Vec<String> = vec![];
    let mut replay: Vec<PathBuf> = vec![];
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = |what: &str| {
            args.next()
                .ok_or_else(|| format!("`{a}` needs {what}\n{USAGE}"))
        };
        let parsed: Result<(), String> = match a.as_str() {
            "--iters" => value("a count").and_then(|v| {
                v.replace('_', "")
                    .parse()
                    .map(|n| iters = n)
                    .map_err(|e| format!("--iters {v}: {e}"))
            }),
            "--seed" => value("a number").and_then(|v| {
                v.parse()
                    .map(|n| seed = n)
                    .map_err(|e| format!("--seed {v}: {e}"))
            }),
            "--target" => value("a name")
                .map(|v| names.extend(v.split(',').filter(|s| !s.is_empty()).map(String::from))),
            "--out" => value("a folder").map(|v| out = PathBuf::from(v)),
            "--replay" => value("a file").map(|v| replay.push(PathBuf::from(v))),
            "--list" => {
                for n in targets::NAMES {
                    println!("{n}");
                }
                return ExitCode::SUCCESS;
            }
            "-h" | "--help" => {
                println!("{USAGE}");
                return ExitCode::SUCCESS;
            }
            other => Err(format!("unknown argument `{other}`\n{USAGE}")),
        };
        if let Err(e) = parsed {
            eprintln!("{e}");
            return ExitCode::from(2);
        }
    }
    if !replay.is_empty() {
        let [name] = names.as_slice() else {
            eprintln!("--replay needs exactly one --target\n{USAGE}");
            return ExitCode::from(2);
        };
        return match targets::build(name) {
            Ok(mut t) => {
                let mut failed = false;
                for f in &replay {
                    match fuzz_common::replay(&mut t, f) {
                        Ok(rep) => {
                            println!("{}: {}", f.display(), rep.line());
                            for l in &rep.failures {
                                println!("  {l}");
                            }
                            failed |= !rep.ok();
                        }
                        Err(e) => {
                            eprintln!("{}: {e}", f.display());
                            failed = true;
                        }
                    }
                }
                if failed {
                    ExitCode::FAILURE
                } else {
                    ExitCode::SUCCESS
                }
            }
            Err(e) => {
                eprintln!("fuzz: cannot set up target `{name}`: {e}");
                ExitCode::from(2)
            }
        };
    }
    if names.is_empty() {
        names = targets::NAMES.iter().map(|s| s.to_string()).collect();
    }
    let mut opts = RunOptions::new(iters, seed, out);
    opts.save_slowest = true;
    let mut failed = false;
    let mut lines = vec![];
    for n in &names {
        let t = match targets::build(n) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("fuzz: cannot set up target `{n}`: {e}");
                return ExitCode::from(2);
            }
        };
        let rep = run_target(&t, &opts);
        println!("{}", rep.line());
        for f in &rep.failures {
            println!("  {f}");
        }
        failed |= !rep.ok();
        lines.push(rep.line());
    }
    if names.len() > 1 {
        println!("--- summary (seed {seed}) ---");
        for l in &lines {
            println!("{l}");
        }
    }
    if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    }
}
