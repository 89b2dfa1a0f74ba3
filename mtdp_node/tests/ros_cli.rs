//! The `mtdp_node` binary's start-up errors: a bad parameter file, a missing or bad parameter
//! and a bad checkpoint each exit with status 2 and one stderr line naming the file or key.

use std::path::{Path, PathBuf};
use std::process::Command;

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mtdp_ros_cli_{}_{tag}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs the node with `args`; returns (exit code, stderr lines that are not log lines).
fn run(args: &[&str]) -> (Option<i32>, Vec<String>) {
    let out = Command::new(env!("CARGO_BIN_EXE_mtdp_node"))
        .args(args)
        .env("ROS_DOMAIN_ID", "231")
        .env("ROS_LOCALHOST_ONLY", "1")
        .output()
        .expect("run mtdp_node");
    let err = String::from_utf8_lossy(&out.stderr);
    let lines = err
        .lines()
        .filter(|l| l.starts_with("mtdp_node:"))
        .map(str::to_string)
        .collect();
    (out.status.code(), lines)
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

fn expect_exit2(args: &[&str], needle: &str) {
    let (code, lines) = run(args);
    assert_eq!(code, Some(2), "args {args:?}: {lines:?}");
    assert_eq!(lines.len(), 1, "{lines:?}");
    assert!(
        lines[0].contains(needle),
        "`{}` does not name `{needle}`",
        lines[0]
    );
}

#[test]
fn ros_cli_bad_parameter_file() {
    let d = tmpdir("file");
    let bad = write(
        &d,
        "broken.yaml",
        "/**:\n  ros__parameters:\n    checkpoint: [unclosed\n",
    );
    expect_exit2(&["--ros-args", "--params-file", &bad], "broken.yaml");
    let missing = d.join("nope.yaml").display().to_string();
    expect_exit2(&["--ros-args", "--params-file", &missing], "nope.yaml");
    let layout = write(&d, "layout.yaml", "checkpoint: x\n");
    expect_exit2(&["--ros-args", "--params-file", &layout], "layout.yaml");
    expect_exit2(&["--ros-args", "--bogus-flag"], "--bogus-flag");
}

#[test]
fn ros_cli_missing_or_bad_parameter() {
    let d = tmpdir("param");
    let f = write(
        &d,
        "p.yaml",
        "/**:\n  ros__parameters:\n    action_joint_names: [action_x, action_y]\n",
    );
    expect_exit2(&["--ros-args", "--params-file", &f], "`checkpoint`");
    expect_exit2(
        &[
            "--ros-args",
            "--params-file",
            &f,
            "-p",
            "checkpoint:=c.safetensors",
            "-p",
            "sampler:=euler",
        ],
        "`sampler`",
    );
    expect_exit2(
        &[
            "--ros-args",
            "--params-file",
            &f,
            "-p",
            "checkpoint:=c.safetensors",
            "-p",
            "control_rate_hz:=-5.0",
        ],
        "`control_rate_hz`",
    );
    let f2 = write(
        &d,
        "q.yaml",
        "/**:\n  ros__parameters:\n    checkpoint: c.safetensors\n",
    );
    expect_exit2(
        &["--ros-args", "--params-file", &f2],
        "`action_joint_names`",
    );
}

#[test]
fn ros_cli_bad_checkpoint() {
    let d = tmpdir("ckpt");
    let junk = write(&d, "junk.safetensors", "this is not a checkpoint");
    let f = write(
        &d,
        "p.yaml",
        &format!(
            "/**:\n  ros__parameters:\n    checkpoint: {junk}\n    action_joint_names: [a, b]\n"
        ),
    );
    expect_exit2(&["--ros-args", "--params-file", &f], "junk.safetensors");
    let absent = d.join("absent.safetensors").display().to_string();
    expect_exit2(
        &[
            "--ros-args",
            "--params-file",
            &f,
            "-p",
            &format!("checkpoint:={absent}"),
        ],
        "absent.safetensors",
    );
}

#[test]
fn ros_cli_shipped_parameter_files_parse() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "yaml") {
            let raw = mtdp::ros::args::read_params_file(&p, "/mtdp_node").unwrap();
            let params = mtdp::ros::params::NodeParams::from_raw(&raw)
                .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert!(params.checkpoint.starts_with("checkpoints"));
            n += 1;
        }
    }
    assert!(n >= 12, "{n} parameter files");
}

/// Every parameter file names a checkpoint that ships in the repository, and matches it:
/// cameras, low-dim size, action size and sampler resolve against the checkpoint's config (what
/// the node checks at start-up), so `make demo` / `scripts/demo.sh` start with any of them.
#[test]
fn ros_cli_shipped_parameter_files_match_their_checkpoints() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut checked = Vec::new();
    for e in std::fs::read_dir(root.join("config")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_none_or(|x| x != "yaml") {
            continue;
        }
        let raw = mtdp::ros::args::read_params_file(&p, "/mtdp_node").unwrap();
        let mut params = mtdp::ros::params::NodeParams::from_raw(&raw).unwrap();
        let ckpt = root.join(&params.checkpoint);
        assert!(
            ckpt.exists(),
            "{} names {}, which is not in checkpoints/: ship it or remove the file",
            p.display(),
            ckpt.display()
        );
        let policy = mtdp::policy::Policy::load(&ckpt)
            .unwrap_or_else(|e| panic!("{}: {}: {e}", p.display(), ckpt.display()));
        params
            .resolve(policy.config())
            .unwrap_or_else(|e| panic!("{} against {}: {e}", p.display(), ckpt.display()));
        checked.push(p.file_name().unwrap().to_string_lossy().into_owned());
    }
    for want in [
        "pusht_lowdim_mtdp.yaml",
        "pusht_lowdim_dp_transformer.yaml",
        "pusht_image_mtdp.yaml",
        "pusht_image_mtdp_i.yaml",
        "pusht_image_dp_transformer.yaml",
        "robosuite_lift_mtdp.yaml",
        "pusht_lowdim_dp_dit.yaml",
        "pusht_lowdim_dp_unet.yaml",
        "pusht_lowdim_mudp.yaml",
        "pusht_lowdim_mudp_i.yaml",
        "robosuite_can_lowdim_mtdp.yaml",
        "robosuite_square_lowdim_mtdp.yaml",
    ] {
        assert!(
            checked.iter().any(|c| c == want),
            "{want} not checked: {checked:?}"
        );
    }
}

#[test]
fn ros_cli_help_lists_every_parameter() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_mtdp_node"))
        .arg("--help")
        .output()
        .expect("run mtdp_node --help");
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("usage: mtdp_node --ros-args"), "{text}");
    for p in mtdp::ros::params::PARAMS {
        assert!(text.contains(p.name), "--help does not list `{}`", p.name);
        assert!(text.contains(p.doc), "--help does not explain `{}`", p.name);
    }
}

/// What an operator sees on stderr at start: the checkpoint with its family and variant, the
/// chunk topic and each lifecycle transition of `autostart` (none of them dropped by the rate
/// limit of the per-message logs).
#[test]
fn ros_cli_start_is_logged() {
    use std::io::{BufRead, BufReader};
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut child = Command::new(env!("CARGO_BIN_EXE_mtdp_node"))
        .args([
            "--ros-args",
            "--params-file",
            "config/pusht_lowdim_mtdp.yaml",
        ])
        .current_dir(&root)
        .env("ROS_DOMAIN_ID", "232")
        .env("ROS_LOCALHOST_ONLY", "1")
        .env_remove("MTDP_LOG")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn mtdp_node");
    let stderr = child.stderr.take().expect("stderr");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let want = [
        "checkpoint checkpoints/pusht_lowdim_mtdp.safetensors: mtdp m_self_attention (pusht_lowdim)",
        "/mtdp_node started: chunks on /mtdp_node/action_chunk",
        "lifecycle: unconfigured -> inactive",
        "lifecycle: inactive -> active",
    ];
    let mut seen = Vec::new();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while !want
        .iter()
        .all(|w| seen.iter().any(|l: &String| l.contains(w)))
    {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        match rx.recv_timeout(left) {
            Ok(l) => seen.push(l),
            Err(_) => break,
        }
    }
    let _ = child.kill();
    let _ = child.wait();
    for w in want {
        assert!(
            seen.iter().any(|l| l.contains(w)),
            "no stderr line with `{w}` in {seen:#?}"
        );
    }
}
