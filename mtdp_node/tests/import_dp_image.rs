//! Importing diffusion_policy's image policies (tests/fixtures/dp_{unet_hybrid_image,
//! transformer_hybrid_image,unet_image}.ckpt.zst, made by diffusion_policy itself:
//! scripts/fixtures/make_dp_image_fixtures.py; facts in tests/fixtures/dp_image_FACTS.md) and
//! reproducing diffusion_policy's own predictions through the `mtdp` CLI: `import-dp`, then
//! `predict` on the fixture's observations and initial noise (DDIM, 10 steps, eta 0, as the
//! fixtures were made). Plus the encoder alone against the fixtures' `obs_features`, and
//! checkpoints whose cfg is edited so that it disagrees with the weights or names an encoder we
//! do not support.

mod common;

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use common::{assert_close, fixture, run_mtdp as mtdp, succeeded as ok, unpacked_fixture_file};
use mtdp::config::PolicyConfig;
use mtdp::policy::{ObsBatch, Policy};
use mtdp::vision::crop::CenterRounding;
use mtdp::vision::{ImageNorm, PoolHead, VisionNorm};

/// Runs `mtdp import-dp` on `ckpt` (with `extra` flags) and returns the written checkpoint.
fn import(ckpt: &Path, extra: &[&str]) -> PathBuf {
    let out_path = ckpt.with_extension(format!("imported{}.safetensors", extra.len()));
    let mut args: Vec<&std::ffi::OsStr> = vec![
        "import-dp".as_ref(),
        ckpt.as_os_str(),
        "-o".as_ref(),
        out_path.as_os_str(),
    ];
    args.extend(extra.iter().map(|s| std::ffi::OsStr::new(*s)));
    ok(&mtdp(&args), "mtdp import-dp");
    out_path
}

/// `mtdp predict` of `ckpt` on fixture `name`'s inputs, with DDIM 10 steps; returns the output.
fn predict(ckpt: &Path, name: &str) -> std::collections::HashMap<String, Tensor> {
    let io = fixture(&format!("{name}.expected.safetensors"));
    let pred = ckpt.with_extension("pred.safetensors");
    let out = mtdp(&[
        "predict".as_ref(),
        ckpt.as_os_str(),
        "--input".as_ref(),
        io.as_os_str(),
        "--output".as_ref(),
        pred.as_os_str(),
        "--sampler".as_ref(),
        "ddim".as_ref(),
        "--steps".as_ref(),
        "10".as_ref(),
    ]);
    ok(&out, "mtdp predict");
    let got = candle_core::safetensors::load(&pred, &Device::Cpu).unwrap();
    let _ = std::fs::remove_file(&pred);
    got
}

fn expected(name: &str) -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(
        fixture(&format!("{name}.expected.safetensors")),
        &Device::Cpu,
    )
    .unwrap()
}

/// Imports fixture `name` (with `extra` import flags), predicts, and compares `action_pred` and
/// `action` with diffusion_policy's within 1e-3 x max(1, |ref|). Returns the imported config.
fn reproduces(name: &str, extra: &[&str]) -> PolicyConfig {
    let ckpt = unpacked_fixture_file(&format!("{name}.ckpt"));
    let imported = import(&ckpt, extra);
    let got = predict(&imported, name);
    let want = expected(name);
    for key in ["action_pred", "action"] {
        assert_close(&got[key], &want[key], 1e-3, &format!("{name} {key}"));
    }
    let a = want["action"].to_vec3::<f32>().unwrap();
    assert_ne!(
        a[0], a[1],
        "{name}: the reference actions are equal for both samples"
    );
    let cfg = Policy::load(&imported).unwrap().config().clone();
    let _ = std::fs::remove_file(&ckpt);
    let _ = std::fs::remove_file(&imported);
    cfg
}

#[test]
fn unet_hybrid_image_reproduces_diffusion_policy() {
    let cfg = reproduces("dp_unet_hybrid_image", &[]);
    let cams = &cfg.obs.cameras;
    assert_eq!(cams.len(), 1);
    assert_eq!(cams[0].name, "image");
    assert_eq!(
        (cams[0].height, cams[0].width, cams[0].crop),
        (76, 92, Some((63, 81)))
    );
    assert_eq!(cams[0].center_rounding, CenterRounding::HalfEven);
    assert_eq!(cams[0].resize, None);
    let v = cfg.obs.vision.as_ref().unwrap();
    assert_eq!(v.norm, VisionNorm::BatchNorm);
    assert_eq!(v.image_norm, ImageNorm::Normalizer);
    assert_eq!(
        v.pool,
        PoolHead::SpatialSoftmax {
            num_keypoints: 32,
            out_dim: 64,
            temperature: 1.0
        }
    );
    assert_eq!(cfg.obs.low_dim.len(), 1);
    assert_eq!(
        (cfg.obs.low_dim[0].name.as_str(), cfg.obs.low_dim[0].dim),
        ("agent_pos", 2)
    );
    // the cfg's own scheduler (DDPM, 100 steps) is what the checkpoint defaults to
    assert_eq!(cfg.sampler.kind, mtdp::diffusion::SamplerKind::Ddpm);
    assert_eq!(cfg.sampler.num_inference_steps, 100);
    assert_eq!(cfg.action_start(), cfg.n_obs_steps - 1);
}

#[test]
fn transformer_hybrid_image_reproduces_diffusion_policy() {
    let cfg = reproduces("dp_transformer_hybrid_image", &[]);
    let names: Vec<&str> = cfg.obs.cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["image", "wrist_image"]);
    assert_eq!(cfg.obs.cameras[1].crop, Some((64, 80)));
    assert_eq!(cfg.obs.vision.as_ref().unwrap().norm, VisionNorm::GroupNorm);
    assert_eq!(cfg.obs.low_dim_total(), 2);
    let mtdp::model::ModelConfig::DpTransformer(m) = &cfg.model else {
        panic!("expected dp_transformer, got {:?}", cfg.model)
    };
    assert_eq!(
        (m.dims.n_layer, m.dims.n_head, m.dims.n_emb, m.dims.cond_dim),
        (2, 4, 64, 130)
    );
    assert!(m.causal_attn);
}

#[test]
fn unet_image_reproduces_diffusion_policy_with_resize_antialias() {
    let cfg = reproduces("dp_unet_image", &["--resize-antialias"]);
    let names: Vec<&str> = cfg.obs.cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["wrist_image", "image"], "shape_meta order");
    for c in &cfg.obs.cameras {
        assert_eq!(c.resize, Some((72, 90)));
        assert_eq!(c.crop, Some((61, 77)));
        assert!(c.resize_antialias);
    }
    let low: Vec<(&str, usize)> = cfg
        .obs
        .low_dim
        .iter()
        .map(|l| (l.name.as_str(), l.dim))
        .collect();
    assert_eq!(
        low,
        [("agent_vel", 3), ("agent_pos", 2)],
        "shape_meta order"
    );
    let v = cfg.obs.vision.as_ref().unwrap();
    // share_rgb_model keeps BatchNorm although use_group_norm is set (diffusion_policy's quirk)
    assert_eq!(v.norm, VisionNorm::BatchNorm);
    assert!(v.share_rgb_model);
    assert_eq!(v.pool, PoolHead::GlobalAvg);
    assert_eq!(cfg.sampler.kind, mtdp::diffusion::SamplerKind::Ddim);
    assert_eq!(cfg.sampler.num_inference_steps, 10);
}

/// Without `--resize-antialias` (the default: diffusion_policy's pinned torchvision 0.13), the
/// resize differs from the fixture's torchvision 0.29 one and so does the prediction; the
/// metadata note says which resize was chosen.
#[test]
fn unet_image_without_resize_antialias_differs_and_says_so() {
    let name = "dp_unet_image";
    let ckpt = unpacked_fixture_file(&format!("{name}.ckpt"));
    let imported = import(&ckpt, &[]);
    let info = ok(&mtdp(&["info".as_ref(), imported.as_os_str()]), "mtdp info");
    assert!(info.contains("without antialiasing"), "{info}");
    assert!(info.contains("--resize-antialias"), "{info}");
    assert!(info.contains("keeps BatchNorm"), "{info}");
    let cfg = Policy::load(&imported).unwrap().config().clone();
    assert!(cfg.obs.cameras.iter().all(|c| !c.resize_antialias));
    let got = predict(&imported, name);
    let want = expected(name);
    let (d, _) = common::max_abs_diff(&got["action_pred"], &want["action_pred"]);
    eprintln!("{name} without antialias: max |action_pred - reference| = {d}");
    // the fixture's metadata `checks.resize_without_antialias_action_pred_max_diff` is ~128
    assert!(d > 10.0, "the resize mode should matter here, max diff {d}");
    let _ = std::fs::remove_file(&ckpt);
    let _ = std::fs::remove_file(&imported);
}

/// A fixture, its import flags, diffusion_policy's per-step feature layout (key, width) and our
/// key order.
type Case<'a> = (
    &'a str,
    &'a [&'a str],
    &'a [(&'a str, usize)],
    &'a [&'a str],
);

/// The encoder alone: our (B, To, F) condition equals the fixture's `obs_features` (rows
/// b*To+t) once diffusion_policy's column order is mapped onto ours.
#[test]
fn encoders_reproduce_the_obs_features() {
    // (fixture, import flags, diffusion_policy's per-step layout, ours)
    let cases: [Case; 3] = [
        (
            "dp_unet_hybrid_image",
            &[],
            &[("agent_pos", 2), ("image", 64)],
            &["image", "agent_pos"],
        ),
        (
            "dp_transformer_hybrid_image",
            &[],
            &[("image", 64), ("agent_pos", 2), ("wrist_image", 64)],
            &["image", "wrist_image", "agent_pos"],
        ),
        (
            "dp_unet_image",
            &["--resize-antialias"],
            &[
                ("image", 512),
                ("wrist_image", 512),
                ("agent_pos", 2),
                ("agent_vel", 3),
            ],
            &["wrist_image", "image", "agent_vel", "agent_pos"],
        ),
    ];
    for (name, extra, dp, ours) in cases {
        let ckpt = unpacked_fixture_file(&format!("{name}.ckpt"));
        let imported = import(&ckpt, extra);
        let policy = Policy::load(&imported).unwrap();
        let want = expected(name);
        let mut obs = ObsBatch::default();
        for c in &policy.config().obs.cameras {
            obs.images.insert(c.name.clone(), want[&c.name].clone());
        }
        let mut off = 0;
        for l in &policy.config().obs.low_dim {
            obs.low_dim
                .insert(l.name.clone(), want["obs"].narrow(2, off, l.dim).unwrap());
            off += l.dim;
        }
        let cond = policy.encode_obs(&obs, false, None).unwrap();
        let (b, to, f) = cond.dims3().unwrap();
        let got = cond.reshape((b * to, f)).unwrap();
        // diffusion_policy's columns in our order
        let mut starts = std::collections::HashMap::new();
        let mut o = 0;
        for (k, d) in dp {
            starts.insert(*k, (o, *d));
            o += d;
        }
        let idx: Vec<u32> = ours
            .iter()
            .flat_map(|k| {
                let (s, d) = starts[k];
                (s as u32)..((s + d) as u32)
            })
            .collect();
        assert_eq!(idx.len(), f);
        let idx = Tensor::new(idx, &Device::Cpu).unwrap();
        let reference = want["obs_features"].index_select(&idx, 1).unwrap();
        assert_close(&got, &reference, 1e-3, &format!("{name} obs_features"));
        let _ = std::fs::remove_file(&ckpt);
        let _ = std::fs::remove_file(&imported);
    }
}

// ---- edited checkpoints -------------------------------------------------------------------

/// Rewrites the zip at `ckpt` with its `data.pkl` passed through `edit`.
fn edit_pickle(ckpt: &Path, edit: impl FnOnce(&mut Vec<u8>)) {
    let bytes = std::fs::read(ckpt).unwrap();
    let mut zin = zip::ZipArchive::new(std::io::Cursor::new(bytes)).unwrap();
    let mut entries = Vec::new();
    for i in 0..zin.len() {
        let mut f = zin.by_index(i).unwrap();
        let mut data = Vec::new();
        f.read_to_end(&mut data).unwrap();
        entries.push((f.name().unwrap().to_string(), data));
    }
    let pkl = entries
        .iter_mut()
        .find(|(n, _)| n.ends_with("data.pkl"))
        .expect("data.pkl");
    edit(&mut pkl.1);
    let file = std::fs::File::create(ckpt).unwrap();
    let mut z = zip::ZipWriter::new(file);
    let o = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        .large_file(true);
    for (n, d) in &entries {
        z.start_file(n.as_str(), o).unwrap();
        z.write_all(d).unwrap();
    }
    z.finish().unwrap();
}

/// A pickle protocol-2 string record (`BINUNICODE`: `X`, 4-byte length, UTF-8).
fn binunicode(s: &str) -> Vec<u8> {
    let mut v = vec![b'X'];
    v.extend_from_slice(&(s.len() as u32).to_le_bytes());
    v.extend_from_slice(s.as_bytes());
    v
}

fn find(hay: &[u8], needle: &[u8], from: usize) -> Option<usize> {
    hay[from..]
        .windows(needle.len())
        .position(|w| w == needle)
        .map(|p| p + from)
}

/// Replaces the string record `old` by `new` (exactly one occurrence: strings are memoized).
fn replace_string(data: &mut Vec<u8>, old: &str, new: &str) {
    let (o, n) = (binunicode(old), binunicode(new));
    let at = find(data, &o, 0).unwrap_or_else(|| panic!("no string `{old}` in the pickle"));
    assert!(find(data, &o, at + 1).is_none(), "`{old}` occurs twice");
    data.splice(at..at + o.len(), n);
}

/// Flips the bool value of cfg key `key` (an omegaconf AnyNode: its state ends with
/// `NEWTRUE|NEWFALSE SETITEMS BUILD`).
fn flip_bool(data: &mut [u8], key: &str) {
    let at = find(data, &binunicode(key), 0).unwrap_or_else(|| panic!("no key `{key}`"));
    let end = (at..data.len() - 2)
        .find(|&i| matches!(data[i], 0x88 | 0x89) && &data[i + 1..i + 3] == b"ub")
        .expect("the node's value");
    data[end] ^= 0x88 ^ 0x89;
}

/// Sets the first small int (`BININT1 old`) after cfg key `key` to `new`.
fn set_int(data: &mut [u8], key: &str, old: u8, new: u8) {
    let at = find(data, &binunicode(key), 0).unwrap_or_else(|| panic!("no key `{key}`"));
    let p = find(data, &[b'K', old], at).expect("the int");
    data[p + 1] = new;
}

/// Imports `ckpt` expecting failure: exit status 1 and one line naming every `needle`.
fn refused(ckpt: &Path, needles: &[&str]) {
    let err = common::assert_import_refused(
        "import-dp",
        ckpt,
        &ckpt.with_extension("refused.safetensors"),
        needles,
    );
    eprintln!("refused: {}", err.trim_end());
}

#[test]
fn cfg_weight_disagreements_are_named() {
    // BatchNorm weights, cfg edited to obs_encoder_group_norm: true
    let ckpt = unpacked_fixture_file("dp_unet_hybrid_image.ckpt");
    edit_pickle(&ckpt, |d| flip_bool(d, "obs_encoder_group_norm"));
    refused(&ckpt, &["disagree", "obs_encoder_group_norm", "BatchNorm"]);
    let _ = std::fs::remove_file(&ckpt);

    // GroupNorm weights, cfg edited to obs_encoder_group_norm: false
    let ckpt = unpacked_fixture_file("dp_transformer_hybrid_image.ckpt");
    edit_pickle(&ckpt, |d| flip_bool(d, "obs_encoder_group_norm"));
    refused(&ckpt, &["obs_encoder_group_norm", "GroupNorm"]);
    let _ = std::fs::remove_file(&ckpt);

    // crop_shape [63, 81] -> [31, 81]: a 1x3 feature map, but the keypoint grid has 6 positions
    let ckpt = unpacked_fixture_file("dp_unet_hybrid_image.ckpt");
    edit_pickle(&ckpt, |d| set_int(d, "crop_shape", 63, 31));
    refused(&ckpt, &["disagree", "pool.pos_x", "6 / 6 positions", "1x3"]);
    let _ = std::fs::remove_file(&ckpt);

    // one shared resnet in the weights, cfg edited to share_rgb_model: false
    let ckpt = unpacked_fixture_file("dp_unet_image.ckpt");
    edit_pickle(&ckpt, |d| flip_bool(d, "share_rgb_model"));
    refused(&ckpt, &["key_model_map.rgb", "share_rgb_model false"]);
    let _ = std::fs::remove_file(&ckpt);
}

#[test]
fn unsupported_encoders_are_named() {
    // R3M
    let ckpt = unpacked_fixture_file("dp_unet_image.ckpt");
    edit_pickle(&ckpt, |d| {
        replace_string(
            d,
            "diffusion_policy.model.vision.model_getter.get_resnet",
            "diffusion_policy.model.vision.model_getter.get_r3m",
        )
    });
    refused(&ckpt, &["get_r3m", "R3M", "not supported"]);
    let _ = std::fs::remove_file(&ckpt);

    // another torchvision resnet
    let ckpt = unpacked_fixture_file("dp_unet_image.ckpt");
    edit_pickle(&ckpt, |d| replace_string(d, "resnet18", "resnet50"));
    refused(&ckpt, &["resnet50", "only resnet18"]);
    let _ = std::fs::remove_file(&ckpt);

    // another obs encoder class
    let ckpt = unpacked_fixture_file("dp_unet_image.ckpt");
    edit_pickle(&ckpt, |d| {
        replace_string(
            d,
            "diffusion_policy.model.vision.multi_image_obs_encoder.MultiImageObsEncoder",
            "diffusion_policy.model.vision.r3m_obs_encoder.R3MObsEncoder",
        )
    });
    refused(
        &ckpt,
        &[
            "R3MObsEncoder",
            "only diffusion_policy's MultiImageObsEncoder",
        ],
    );
    let _ = std::fs::remove_file(&ckpt);

    // an image policy class we do not map
    let ckpt = unpacked_fixture_file("dp_unet_hybrid_image.ckpt");
    edit_pickle(&ckpt, |d| {
        replace_string(
            d,
            "diffusion_policy.policy.diffusion_unet_hybrid_image_policy.DiffusionUnetHybridImagePolicy",
            "diffusion_policy.policy.diffusion_unet_video_policy.DiffusionUnetVideoPolicy",
        )
    });
    refused(&ckpt, &["DiffusionUnetVideoPolicy", "image policy"]);
    let _ = std::fs::remove_file(&ckpt);
}

/// `random_crop: false` in `MultiImageObsEncoder` means no crop at all (diffusion_policy's
/// CenterCrop is overwritten); `eval_fixed_crop: false` in a hybrid means robomimic crops at
/// random in evaluation, which we replace by the center crop. Both are imported and noted.
#[test]
fn crop_quirks_are_imported_and_noted() {
    let ckpt = unpacked_fixture_file("dp_unet_image.ckpt");
    edit_pickle(&ckpt, |d| flip_bool(d, "random_crop"));
    let imported = import(&ckpt, &["--resize-antialias"]);
    let cfg = Policy::load(&imported).unwrap().config().clone();
    assert!(
        cfg.obs.cameras.iter().all(|c| c.crop.is_none()),
        "{:?}",
        cfg.obs.cameras
    );
    let info = ok(&mtdp(&["info".as_ref(), imported.as_os_str()]), "mtdp info");
    assert!(info.contains("random_crop is false"), "{info}");
    assert!(info.contains("with antialiasing"), "{info}");
    let _ = std::fs::remove_file(&ckpt);
    let _ = std::fs::remove_file(&imported);

    let ckpt = unpacked_fixture_file("dp_unet_hybrid_image.ckpt");
    edit_pickle(&ckpt, |d| flip_bool(d, "eval_fixed_crop"));
    let imported = import(&ckpt, &[]);
    let cfg = Policy::load(&imported).unwrap().config().clone();
    assert_eq!(cfg.obs.cameras[0].crop, Some((63, 81)));
    let info = ok(&mtdp(&["info".as_ref(), imported.as_os_str()]), "mtdp info");
    assert!(info.contains("eval_fixed_crop is false"), "{info}");
    // the prediction is still the fixture's (made with the fixed crop)
    let got = predict(&imported, "dp_unet_hybrid_image");
    let want = expected("dp_unet_hybrid_image");
    assert_close(
        &got["action_pred"],
        &want["action_pred"],
        1e-3,
        "eval_fixed_crop false",
    );
    let _ = std::fs::remove_file(&ckpt);
    let _ = std::fs::remove_file(&imported);
}

/// The unedited fixtures still import after a no-op rewrite (the editing helpers are sound).
#[test]
fn rewritten_fixture_still_imports() {
    let ckpt = unpacked_fixture_file("dp_transformer_hybrid_image.ckpt");
    edit_pickle(&ckpt, |_| {});
    let imported = import(&ckpt, &[]);
    assert!(imported.exists());
    let _ = std::fs::remove_file(&ckpt);
    let _ = std::fs::remove_file(&imported);
}

/// A `data.pkl` that calls `os.system("touch <marker>")` when unpickled by Python: the
/// importer records the call instead of making it, and refuses the file in one line.
#[test]
fn a_pickle_calling_an_unknown_global_is_refused_and_never_executed() {
    let ckpt = unpacked_fixture_file("dp_unet_hybrid_image.ckpt");
    let marker = ckpt.with_extension("executed");
    let cmd = format!("touch {}", marker.display());
    edit_pickle(&ckpt, |d| {
        let mut p = b"\x80\x02cos\nsystem\n".to_vec();
        p.extend(binunicode(&cmd));
        p.extend_from_slice(b"\x85R.");
        *d = p;
    });
    refused(&ckpt, &["not a dict"]);
    assert!(!marker.exists(), "the pickled call ran");
    let _ = std::fs::remove_file(&ckpt);
}
