//! Importing LeRobot DiffusionPolicy folders (tests/fixtures/lerobot/, made by LeRobot itself:
//! scripts/fixtures/make_lerobot_fixtures.py) and reproducing LeRobot's own actions through the
//! `mtdp` CLI: `import-lerobot`, then `predict` on the fixture's observation window and noise.

mod common;

use std::path::{Path, PathBuf};

use candle_core::Device;
use common::{assert_close, run_mtdp as mtdp, succeeded as ok, unpacked_fixture_dir};

/// `mtdp import-lerobot dir`: the converted checkpoint's path.
fn import_dir(dir: &Path) -> PathBuf {
    let ckpt = dir.join("imported.safetensors");
    let out = mtdp(&[
        "import-lerobot".as_ref(),
        dir.as_os_str(),
        "-o".as_ref(),
        ckpt.as_os_str(),
    ]);
    ok(&out, "mtdp import-lerobot");
    ckpt
}

/// Imports fixture `name` and returns (unpacked folder, converted checkpoint).
fn import(name: &str) -> (PathBuf, PathBuf) {
    let dir = unpacked_fixture_dir(&format!("lerobot/{name}"));
    let ckpt = import_dir(&dir);
    (dir, ckpt)
}

type Tensors = std::collections::HashMap<String, candle_core::Tensor>;

/// `mtdp predict` on the folder's io.safetensors: (LeRobot's tensors, ours).
fn predict_io(dir: &Path, ckpt: &Path) -> (Tensors, Tensors) {
    let io = dir.join("io.safetensors");
    let pred = dir.join("pred.safetensors");
    let out = mtdp(&[
        "predict".as_ref(),
        ckpt.as_os_str(),
        "--input".as_ref(),
        io.as_os_str(),
        "--output".as_ref(),
        pred.as_os_str(),
    ]);
    ok(&out, "mtdp predict");
    let want = candle_core::safetensors::load(&io, &Device::Cpu).unwrap();
    let got = candle_core::safetensors::load(&pred, &Device::Cpu).unwrap();
    (want, got)
}

/// `mtdp predict` on the fixture's io.safetensors, compared with LeRobot's `action` and
/// `action_pred` within 1e-3 x max(1, |ref|).
fn reproduces(name: &str) {
    let (dir, ckpt) = import(name);
    let (want, got) = predict_io(&dir, &ckpt);
    for key in ["action_pred", "action"] {
        assert_close(&got[key], &want[key], 1e-3, &format!("{name} {key}"));
    }
    // the actions differ across the batch (the fixture is not degenerate)
    let a = want["action"].to_vec3::<f32>().unwrap();
    assert_ne!(
        a[0], a[1],
        "{name}: the reference actions are equal for both samples"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn gn_shared_ddim_reproduces_lerobot() {
    reproduces("gn_shared_ddim");
}

#[test]
fn bn_per_camera_env_reproduces_lerobot() {
    reproduces("bn_per_camera_env");
}

#[test]
fn ddpm_env_state_reproduces_lerobot_with_its_noises() {
    reproduces("ddpm_env_state");
}

#[test]
fn legacy_in_model_stats_reproduces_lerobot_0_3() {
    reproduces("legacy_in_model_stats");
}

/// LeRobot 0.3 may save the action statistics only under `normalize_targets` (see stats.rs):
/// the importer finds them there and predicts the same.
#[test]
fn legacy_action_stats_under_normalize_targets_only() {
    let dir = unpacked_fixture_dir("lerobot/legacy_in_model_stats");
    let m = dir.join("model.safetensors");
    let ts = candle_core::safetensors::load(&m, &Device::Cpu).unwrap();
    assert!(ts
        .keys()
        .any(|k| k.starts_with("unnormalize_outputs.buffer_action.")));
    assert!(ts
        .keys()
        .any(|k| k.starts_with("normalize_targets.buffer_action.")));
    let kept: Vec<(String, candle_core::Tensor)> = ts
        .into_iter()
        .filter(|(k, _)| !k.starts_with("unnormalize_outputs."))
        .collect();
    safetensors::tensor::serialize_to_file(kept.iter().map(|(k, t)| (k.as_str(), t)), None, &m)
        .unwrap();
    let ckpt = import_dir(&dir);
    let (want, got) = predict_io(&dir, &ckpt);
    assert_close(
        &got["action"],
        &want["action"],
        1e-3,
        "legacy action (targets' stats)",
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn info_names_cameras_low_dim_layout_and_source() {
    let (dir, ckpt) = import("bn_per_camera_env");
    let info = ok(&mtdp(&["info".as_ref(), ckpt.as_os_str()]), "mtdp info");
    assert!(info.contains("model: dp_unet"), "{info}");
    assert!(info.contains("camera "), "{info}");
    assert!(info.contains("low-dim state"), "{info}");
    assert!(info.contains("low-dim environment_state"), "{info}");
    assert!(info.contains("BatchNorm"), "{info}");
    assert!(
        info.contains("imported from: ")
            && info.contains("LeRobot policy folder, statistics processors"),
        "{info}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Runs `mtdp import-lerobot` on `dir` expecting failure: status 1 and one line naming `needle`.
fn refused(dir: &Path, needle: &str) {
    common::assert_import_refused(
        "import-lerobot",
        dir,
        &dir.join("out.safetensors"),
        &[needle],
    );
}

fn edit_config(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join("config.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

#[test]
fn bad_folders_give_one_clear_line() {
    let fresh = || unpacked_fixture_dir("lerobot/gn_shared_ddim");

    let d = fresh();
    std::fs::remove_file(d.join("config.json")).unwrap();
    refused(&d, "no config.json");

    for other in ["act", "pi0"] {
        let d = fresh();
        edit_config(&d, |v| v["type"] = other.into());
        refused(&d, &format!("policy type `{other}`"));
    }

    let d = fresh();
    edit_config(&d, |v| v["use_magic_attention"] = true.into());
    refused(&d, "unknown field `use_magic_attention`");

    let d = fresh();
    edit_config(&d, |v| v["vision_backbone"] = "resnet50".into());
    refused(&d, "vision_backbone `resnet50`");

    let d = fresh();
    edit_config(&d, |v| {
        v.as_object_mut().unwrap().remove("horizon");
    });
    refused(&d, "`horizon` is missing");

    let d = fresh();
    edit_config(&d, |v| v["noise_scheduler_type"] = "DPMSolver".into());
    refused(&d, "noise_scheduler_type `DPMSolver`");

    // weights that do not fit the config
    let d = fresh();
    edit_config(&d, |v| {
        let dims = v["down_dims"].as_array().unwrap().clone();
        let doubled: Vec<serde_json::Value> = dims
            .iter()
            .map(|x| (x.as_u64().unwrap() * 2).into())
            .collect();
        v["down_dims"] = doubled.into();
    });
    refused(&d, "do not fit config.json");

    // a truncated weight file
    let d = fresh();
    let m = d.join("model.safetensors");
    let bytes = std::fs::read(&m).unwrap();
    std::fs::write(&m, &bytes[..bytes.len() / 2]).unwrap();
    refused(&d, "model.safetensors");

    // statistics missing for a normalized feature
    let d = fresh();
    let stats = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .contains("preprocessor_step")
        })
        .expect("a preprocessor state file");
    let ts = candle_core::safetensors::load(&stats, &Device::Cpu).unwrap();
    let kept: Vec<(String, candle_core::Tensor)> = ts
        .into_iter()
        .filter(|(k, _)| !k.starts_with("observation.state."))
        .collect();
    safetensors::tensor::serialize_to_file(kept.iter().map(|(k, t)| (k.as_str(), t)), None, &stats)
        .unwrap();
    refused(&d, "observation.state");
}
