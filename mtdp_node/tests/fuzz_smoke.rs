//! Fuzz smoke test (issue 14): every fuzz target of `tests/fuzz_common/` with its
//! `smoke_iters` mutated inputs (10 000 unless a target says why fewer) and a fixed seed. Fails
//! on any panic, any input over 1 s and any single allocation over 1 GiB, naming the saved
//! inputs (under `target/fuzz_smoke/<target>/`). Long runs: `cargo run --release -p mtdp_node
//! --example fuzz -- --iters 1000000`.

mod fuzz_common;

use std::path::{Path, PathBuf};

use fuzz_common::{run_target, targets, RunOptions};

/// The fixed seed of the smoke runs.
const SEED: u64 = 14;

fn out_dir() -> PathBuf {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    crate_dir
        .parent()
        .unwrap_or(crate_dir)
        .join("target/fuzz_smoke")
}

/// Runs the targets one after the other in this test's thread (so that the per-thread
/// allocation record and the peak RSS belong to one target at a time).
fn smoke(names: &[&str]) {
    let mut bad = vec![];
    for name in names {
        let t = targets::build(name).unwrap_or_else(|e| panic!("target {name}: {e}"));
        let mut opts = RunOptions::new(t.smoke_iters, SEED, out_dir());
        // other tests run in parallel threads of this process: the peak is the process's
        opts.reset_peak_rss = false;
        let rep = run_target(&t, &opts);
        eprintln!("{}", rep.line());
        if !rep.ok() {
            bad.push(format!(
                "{}\n    {}",
                rep.line(),
                rep.failures.join("\n    ")
            ));
        }
    }
    assert!(bad.is_empty(), "fuzz failures:\n{}", bad.join("\n"));
}

#[test]
fn fuzz_cdr_messages() {
    let names: Vec<&str> = targets::NAMES
        .iter()
        .copied()
        .filter(|n| n.starts_with("cdr_"))
        .collect();
    smoke(&names);
}

#[test]
fn fuzz_checkpoint() {
    smoke(&["checkpoint"]);
}

#[test]
fn fuzz_checkpoint_config() {
    smoke(&["checkpoint_config"]);
}

#[test]
fn fuzz_ckpt_zip() {
    smoke(&["ckpt_zip"]);
}

#[test]
fn fuzz_ckpt_pickle() {
    smoke(&["ckpt_pickle"]);
}

#[test]
fn fuzz_ckpt_pickle_zip() {
    smoke(&["ckpt_pickle_zip"]);
}

#[test]
fn fuzz_command_line_and_params_file() {
    smoke(&["ros_args", "params_file"]);
}

/// The harness itself: a panic, a slow input and a 2 GiB request are each reported.
#[test]
fn harness_reports_panics_hangs_and_huge_allocations() {
    let t = fuzz_common::Target {
        name: "harness_self_test",
        seeds: vec![
            b"ok".to_vec(),
            b"panic".to_vec(),
            b"alloc".to_vec(),
            b"slow".to_vec(),
        ],
        dict: vec![],
        max_len: 16,
        text: false,
        smoke_iters: 4,
        custom: None,
        run: Box::new(|input| match input {
            b"panic" => panic!("boom"),
            b"alloc" => {
                // reserved, never touched: no memory is used
                let v: Vec<u8> = Vec::with_capacity(2 << 30);
                std::hint::black_box(v.capacity()) > 0
            }
            b"slow" => {
                std::thread::sleep(std::time::Duration::from_millis(1100));
                true
            }
            _ => true,
        }),
    };
    let mut opts = RunOptions::new(4, SEED, out_dir());
    opts.reset_peak_rss = false;
    let rep = run_target(&t, &opts);
    assert_eq!(rep.inputs, 4);
    assert_eq!(
        (rep.panics, rep.hangs, rep.big_allocs),
        (1, 1, 1),
        "{}",
        rep.line()
    );
    assert!(rep.max_alloc_bytes >= 2 << 30);
    assert!(rep.max_input_ms > 1000.0);
    assert!(
        rep.failures.iter().any(|f| f.contains("boom")),
        "{:?}",
        rep.failures
    );
    assert!(!rep.ok());
}

#[test]
fn every_target_has_a_test() {
    let covered = |n: &str| {
        n.starts_with("cdr_")
            || [
                "checkpoint",
                "checkpoint_config",
                "ckpt_zip",
                "ckpt_pickle",
                "ckpt_pickle_zip",
                "ros_args",
                "params_file",
            ]
            .contains(&n)
    };
    for n in targets::NAMES {
        assert!(covered(n), "fuzz target {n} is not run by fuzz_smoke");
    }
}
