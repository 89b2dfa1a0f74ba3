//! Dataset readers and sequence sampling against files written by the Python packages users make
//! them with (zarr v2, h5py, numpy): `tests/py/make_datasets.py` writes them (its docstring gives
//! the formula behind every value), these tests read them back with the Rust readers.
//!
//! The interpreter is `$MTDP_PYTHON`, else `<repo>/.venv/bin/python` (made by `make setup`); the
//! tests fail, saying so, when neither has `zarr<3`, `h5py` and `numpy`.

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use candle_core::Device;
use mtdp::config::{CameraSpec, LowDimSpec, ObsSpec};
use mtdp::dataset::numpy_rng::NumpyRng;
use mtdp::dataset::sequence::{create_indices, downsample_mask, val_mask, Window};
use mtdp::dataset::{
    replay_zarr, robomimic_hdf5, Array, DatasetConfig, EpochPlan, Layout, ReplayBuffer,
    SequenceConfig, SequenceDataset, Split, View,
};
use mtdp::normalizer::{Affine, NormMode};

const ENDS: [usize; 3] = [5, 8, 15];

mod py_files;

use py_files::{assert_names, err_text};

/// The files, written once per test run.
fn files() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| py_files::write_files("make_datasets.py", "dataset_files"))
}

fn f(name: &str) -> PathBuf {
    files().join(name)
}

fn pusht(keys: &[&str]) -> ReplayBuffer {
    replay_zarr::read(&f("pusht.zarr"), keys).unwrap()
}

fn lowdim_spec() -> ObsSpec {
    ObsSpec {
        low_dim: vec![LowDimSpec {
            name: "obs".into(),
            dim: 20,
        }],
        ..Default::default()
    }
}

fn image_spec(h: usize, w: usize, cam: &str) -> ObsSpec {
    ObsSpec {
        cameras: vec![CameraSpec {
            name: cam.into(),
            height: h,
            width: w,
            crop: None,
            resize: None,
            resize_antialias: true,
            center_rounding: Default::default(),
        }],
        low_dim: vec![LowDimSpec {
            name: "agent_pos".into(),
            dim: 2,
        }],
        vision: None,
    }
}

fn pusht_img(i: usize, h: usize, w: usize, c: usize) -> u8 {
    ((7 * i + 3 * h + 5 * w + 11 * c) % 256) as u8
}

#[test]
fn zarr_values_equal_what_python_wrote() {
    let b = pusht(&["img", "state", "keypoint", "action", "velocity"]);
    assert_eq!(b.episode_ends(), &ENDS);
    assert_eq!(b.n_episodes(), 3);
    assert_eq!(b.n_steps(), 15);
    assert_eq!(b.episode_range(1), 5..8);
    assert_eq!(
        b.keys().collect::<Vec<_>>(),
        ["action", "img", "keypoint", "state", "velocity"]
    );

    // blosc lz4, 4-step chunks (the last one partial), kept as bytes
    let img = b.get("img").unwrap();
    assert_eq!(img.shape(), &[15, 96, 96, 3]);
    assert!(img.is_image());
    let px = img.as_u8().unwrap();
    for i in 0..15 {
        for h in 0..96 {
            for w in 0..96 {
                for c in 0..3 {
                    assert_eq!(px[((i * 96 + h) * 96 + w) * 3 + c], pusht_img(i, h, w, c));
                }
            }
        }
    }
    // blosc zstd bitshuffle
    let state = b.get("state").unwrap();
    assert_eq!(state.shape(), &[15, 5]);
    for (n, v) in state.as_f32().unwrap().iter().enumerate() {
        assert_eq!(*v, (n / 5) as f32 + (n % 5) as f32 / 10.0);
    }
    // zstd, 6-step chunks, 3-D
    let kp = b.get("keypoint").unwrap();
    assert_eq!(kp.shape(), &[15, 9, 2]);
    assert_eq!(kp.row_len(), 18);
    for (n, v) in kp.as_f32().unwrap().iter().enumerate() {
        let (i, p, c) = (n / 18, (n % 18) / 2, n % 2);
        assert_eq!(*v, (100 * i + 2 * p + c) as f32 + 0.25);
    }
    // gzip
    let act = b.get("action").unwrap();
    assert_eq!(act.as_f32().unwrap()[2 * 14 + 1], 141.5);
    for (n, v) in act.as_f32().unwrap().iter().enumerate() {
        assert_eq!(*v, (10 * (n / 2) + n % 2) as f32 + 0.5);
    }
    // float64, uncompressed -> f32
    let vel = b.get("velocity").unwrap();
    for (n, v) in vel.as_f32().unwrap().iter().enumerate() {
        assert_eq!(*v, -((n / 2) as f32) - (n % 2) as f32 / 4.0);
    }
}

#[test]
fn zarr_reads_only_the_keys_asked_for() {
    let b = pusht(&["action"]);
    assert_eq!(b.keys().collect::<Vec<_>>(), ["action"]);
    assert_eq!(b.get("action").unwrap().shape(), &[15, 2]);
    assert_names(
        &err_text(b.get("state")),
        &["pusht.zarr", "state", "action"],
    );
}

#[test]
fn pusht_lowdim_view_is_keypoints_then_agent_pos() {
    let view = View::new(&Layout::PushtLowdim, &lowdim_spec(), None).unwrap();
    assert_eq!(view.source_keys(), ["keypoint", "state", "action"]);
    let raw = pusht(&view.source_keys());
    let b = view.apply(&raw).unwrap();
    view.check_against(&b, &lowdim_spec()).unwrap();
    let obs = b.get("obs").unwrap();
    assert_eq!(obs.shape(), &[15, 20]);
    let v = obs.as_f32().unwrap();
    for i in 0..15 {
        let row = &v[i * 20..(i + 1) * 20];
        for (k, x) in row[..18].iter().enumerate() {
            assert_eq!(*x, (100 * i + k) as f32 + 0.25, "keypoint {k} of step {i}");
        }
        assert_eq!(row[18], i as f32);
        assert_eq!(row[19], i as f32 + 0.1);
    }
    assert_eq!(b.episode_ends(), &ENDS);
}

#[test]
fn pusht_image_view_shares_the_frames() {
    let spec = image_spec(96, 96, "image");
    let view = View::new(&Layout::PushtImage, &spec, None).unwrap();
    let raw = pusht(&view.source_keys());
    let b = view.apply(&raw).unwrap();
    view.check_against(&b, &spec).unwrap();
    assert_eq!(b.get("image").unwrap(), raw.get("img").unwrap());
    assert!(std::ptr::eq(
        b.get("image").unwrap().as_u8().unwrap().as_ptr(),
        raw.get("img").unwrap().as_u8().unwrap().as_ptr()
    ));
    assert_eq!(
        b.get("agent_pos").unwrap().as_f32().unwrap()[..4],
        [0.0, 0.1, 1.0, 1.1]
    );
    // a camera of another size than the spec
    let small = image_spec(84, 84, "image");
    assert_names(
        &err_text(view.check_against(&b, &small)),
        &["pusht.zarr", "image", "96x96", "84x84"],
    );
}

fn rows(w: &Window, h: usize) -> Vec<usize> {
    (0..h).map(|t| w.row(t)).collect()
}

fn win(buffer_start: usize, buffer_end: usize, sample_start: usize, sample_end: usize) -> Window {
    Window {
        buffer_start,
        buffer_end,
        sample_start,
        sample_end,
    }
}

#[test]
fn windows_and_padding_match_hand_computed_indices() {
    // horizon 4, To 2 (pad before 1), Ta 3 (pad after 2), episodes of 5, 3, 7 steps
    let w = create_indices(&ENDS, 4, &[true; 3], 1, 2);
    assert_eq!(w.len(), 5 + 3 + 7);
    // episode 0 (rows 0..5): starts -1..=3
    assert_eq!(w[0], win(0, 3, 1, 4));
    assert_eq!(rows(&w[0], 4), [0, 0, 1, 2]);
    assert_eq!(w[1], win(0, 4, 0, 4));
    assert_eq!(w[2], win(1, 5, 0, 4));
    assert_eq!(w[3], win(2, 5, 0, 3));
    assert_eq!(rows(&w[3], 4), [2, 3, 4, 4]);
    assert_eq!(w[4], win(3, 5, 0, 2));
    assert_eq!(rows(&w[4], 4), [3, 4, 4, 4]);
    // episode 1 (rows 5..8), shorter than the horizon: padded on both sides
    assert_eq!(w[5], win(5, 8, 1, 4));
    assert_eq!(rows(&w[5], 4), [5, 5, 6, 7]);
    assert_eq!(w[6], win(5, 8, 0, 3));
    assert_eq!(rows(&w[6], 4), [5, 6, 7, 7]);
    assert_eq!(w[7], win(6, 8, 0, 2));
    assert_eq!(rows(&w[7], 4), [6, 7, 7, 7]);
    // episode 2 (rows 8..15): first and last window
    assert_eq!(w[8], win(8, 11, 1, 4));
    assert_eq!(rows(&w[8], 4), [8, 8, 9, 10]);
    assert_eq!(w[14], win(13, 15, 0, 2));
    assert_eq!(rows(&w[14], 4), [13, 14, 14, 14]);

    // masked episodes give no windows
    let m = create_indices(&ENDS, 4, &[true, false, true], 1, 2);
    assert_eq!(m.len(), 12);
    assert_eq!(m[5], w[8]);
    // PushT's horizon 16, To 2, Ta 8: an episode needs at least 16 - 1 - 7 = 8 steps
    assert!(create_indices(&ENDS, 16, &[true; 3], 1, 7).is_empty());
    let long = create_indices(&[8, 20], 16, &[true, true], 1, 7);
    assert_eq!(long[0], win(0, 8, 1, 9));
    // episode 0 (8 steps): the one start -1; episode 1 (12 steps): starts -1..=3
    assert_eq!(long.len(), 1 + 5);
    assert_eq!(long[1], win(8, 20, 1, 13));
    assert_eq!(long[5], win(11, 20, 0, 9));
    assert_eq!(rows(&long[5], 16)[8..], [19; 8]);
    // pads are clamped to horizon - 1: starts -1..=2
    assert_eq!(create_indices(&[3], 2, &[true], 9, 9).len(), 4);
}

#[test]
fn windows_equal_clamped_episode_indices() {
    // an independent definition: window step t of start s shows episode step clamp(s + t, 0, L-1)
    let ends = [1usize, 4, 9, 25, 26, 40];
    for h in 1..10 {
        for pb in 0..4 {
            for pa in 0..9 {
                let w = create_indices(&ends, h, &[true; 6], pb, pa);
                let (pb, pa) = (pb.min(h - 1) as i64, pa.min(h - 1) as i64);
                let mut k = 0;
                let mut start = 0usize;
                for &end in &ends {
                    let len = (end - start) as i64;
                    for s in -pb..=(len - h as i64 + pa) {
                        let expect: Vec<usize> = (0..h as i64)
                            .map(|t| start + (s + t).clamp(0, len - 1) as usize)
                            .collect();
                        assert_eq!(rows(&w[k], h), expect, "h {h} pads {pb}/{pa} start {s}");
                        k += 1;
                    }
                    start = end;
                }
                assert_eq!(k, w.len());
            }
        }
    }
}

fn lowdim_dataset(seq: &SequenceConfig) -> SequenceDataset {
    let view = View::new(&Layout::PushtLowdim, &lowdim_spec(), None).unwrap();
    let b = view.apply(&pusht(&view.source_keys())).unwrap();
    SequenceDataset::new(Arc::new(b), seq, &[true; 3]).unwrap()
}

#[test]
fn batches_hold_the_window_rows() {
    let ds = lowdim_dataset(&SequenceConfig::new(4, 2, 3));
    assert_eq!(ds.len(), 15);
    assert_eq!(ds.obs_keys().collect::<Vec<_>>(), ["obs"]);
    let b = ds.batch(&[0, 7, 14]).unwrap();
    let obs = &b.obs["obs"];
    assert_eq!(obs.shape, [3, 4, 20]);
    assert_eq!(b.action.shape, [3, 4, 2]);
    let want_rows = [[0, 0, 1, 2], [6, 7, 7, 7], [13, 14, 14, 14]];
    for (bi, rs) in want_rows.iter().enumerate() {
        for (t, &r) in rs.iter().enumerate() {
            let o = &obs.data[(bi * 4 + t) * 20..(bi * 4 + t + 1) * 20];
            assert_eq!(o[0], (100 * r) as f32 + 0.25);
            assert_eq!(o[19], r as f32 + 0.1);
            let a = &b.action.data[(bi * 4 + t) * 2..(bi * 4 + t + 1) * 2];
            assert_eq!(a, [(10 * r) as f32 + 0.5, (10 * r) as f32 + 1.5]);
        }
    }
    // only the first To observation steps
    let ds2 = lowdim_dataset(&SequenceConfig::new(4, 2, 3).with_obs_steps(2));
    let mut b2 = ds2.batch(&[0]).unwrap();
    assert_eq!(b2.obs["obs"].shape, [1, 2, 20]);
    assert_eq!(b2.obs["obs"].data[..], obs.data[..40]);
    assert_eq!(b2.action.shape, [1, 4, 2]);
    // buffers are reused and resized
    ds2.gather(&[7, 14], &mut b2).unwrap();
    assert_eq!(b2.obs["obs"].data.len(), 2 * 2 * 20);
    assert_eq!(b2.samples, [7, 14]);
    let t = b2.action.to_tensor(&Device::Cpu).unwrap();
    assert_eq!(t.dims(), [2, 4, 2]);
    assert!(ds2.batch(&[15]).is_err());
}

#[test]
fn image_batches_are_chw_floats_in_0_1() {
    let spec = image_spec(96, 96, "image");
    let view = View::new(&Layout::PushtImage, &spec, None).unwrap();
    let b = Arc::new(view.apply(&pusht(&view.source_keys())).unwrap());
    let ds = SequenceDataset::new(
        b,
        &SequenceConfig::new(4, 2, 3).with_obs_steps(2),
        &[true; 3],
    )
    .unwrap();
    let batch = ds.batch(&[5, 2]).unwrap();
    let img = &batch.obs["image"];
    assert_eq!(img.shape, [2, 2, 3, 96, 96]);
    // window 5 shows rows [5, 5], window 2 shows rows [1, 2]
    for (bi, rs) in [[5usize, 5], [1, 2]].iter().enumerate() {
        for (t, &r) in rs.iter().enumerate() {
            for c in 0..3 {
                for (h, w) in [(0, 0), (17, 80), (95, 95), (50, 3)] {
                    let got = img.data[(((bi * 2 + t) * 3 + c) * 96 + h) * 96 + w];
                    assert_eq!(got, (pusht_img(r, h, w, c) as f64 / 255.0) as f32);
                }
            }
        }
    }
    assert_eq!(batch.obs["agent_pos"].shape, [2, 2, 2]);
    assert_eq!(
        batch.obs["agent_pos"].data,
        [5.0, 5.1, 5.0, 5.1, 1.0, 1.1, 2.0, 2.1]
    );
}

#[derive(serde::Deserialize)]
struct RngCases {
    pcg64_raw: std::collections::BTreeMap<String, Vec<u64>>,
    val_mask: Vec<ValCase>,
    downsample: Vec<DownCase>,
}
#[derive(serde::Deserialize)]
struct ValCase {
    n: usize,
    ratio: f64,
    seed: u64,
    val: Vec<usize>,
}
#[derive(serde::Deserialize)]
struct DownCase {
    n: usize,
    ratio: f64,
    max_n: usize,
    seed: u64,
    train: Vec<usize>,
}

fn on(mask: &[bool]) -> Vec<usize> {
    (0..mask.len()).filter(|&i| mask[i]).collect()
}

#[test]
fn split_picks_the_same_episodes_as_diffusion_policy() {
    let text = std::fs::read_to_string(f("numpy_rng.json")).unwrap();
    let cases: RngCases = serde_json::from_str(&text).unwrap();
    for (seed, raw) in &cases.pcg64_raw {
        let mut r = NumpyRng::new(seed.parse().unwrap());
        let got: Vec<u64> = (0..raw.len()).map(|_| r.next_u64()).collect();
        assert_eq!(&got, raw, "PCG64({seed})");
    }
    for c in &cases.val_mask {
        assert_eq!(
            on(&val_mask(c.n, c.ratio, c.seed)),
            c.val,
            "get_val_mask({}, {}, {})",
            c.n,
            c.ratio,
            c.seed
        );
    }
    for c in &cases.downsample {
        let rest: Vec<bool> = val_mask(c.n, c.ratio, c.seed).iter().map(|v| !v).collect();
        let got = downsample_mask(&rest, Some(c.max_n), c.seed);
        assert_eq!(
            on(&got),
            c.train,
            "downsample_mask n {} max {}",
            c.n,
            c.max_n
        );
        let s = Split::new(c.n, c.ratio, Some(c.max_n), c.seed).unwrap();
        assert_eq!(on(&s.train), c.train);
    }
}

#[test]
fn split_is_by_episode_and_reproducible() {
    let view = View::new(&Layout::PushtLowdim, &lowdim_spec(), None).unwrap();
    let b = Arc::new(view.apply(&pusht(&view.source_keys())).unwrap());
    let s = Split::new(3, 0.34, None, 42).unwrap();
    assert_eq!(s, Split::new(3, 0.34, None, 42).unwrap());
    assert_eq!(s.val_episodes().len(), 1);
    assert_eq!(s.train_episodes().len(), 2);
    let seq = SequenceConfig::new(4, 2, 3);
    let train = SequenceDataset::new(b.clone(), &seq, &s.train).unwrap();
    let val = SequenceDataset::new(b.clone(), &seq, &s.val).unwrap();
    assert_eq!(train.len() + val.len(), 15);
    let episode_of = |row: usize| ENDS.iter().position(|&e| row < e).unwrap();
    for w in train.windows() {
        assert!(s.train[episode_of(w.buffer_start)]);
        assert_eq!(episode_of(w.buffer_start), episode_of(w.buffer_end - 1));
    }
    for w in val.windows() {
        assert!(s.val[episode_of(w.buffer_start)]);
    }
    // max_train_episodes: validation is every episode outside the training set
    let d = Split::new(206, 0.02, Some(90), 42).unwrap();
    assert_eq!(d.train_episodes().len(), 90);
    assert_eq!(d.val_episodes().len(), 206 - 90);
    assert!(d.train.iter().zip(&d.val).all(|(t, v)| t != v));
    assert!(Split::new(3, 1.5, None, 0).is_err());
    // the epoch order depends only on (seed, epoch)
    let p = EpochPlan::new(train.len(), 4, Some((7, 3)), false);
    assert_eq!(p, EpochPlan::new(train.len(), 4, Some((7, 3)), false));
    let batches: Vec<_> = train.iter(&p).collect::<Result<_, _>>().unwrap();
    assert_eq!(batches.len(), p.n_batches());
    assert_eq!(batches[0].samples, p.batch(0));
}

#[test]
fn robomimic_values_order_masks_and_env_args() {
    let keys = ["agentview_image", "robot0_eef_pos", "robot0_gripper_qpos"];
    let r = robomimic_hdf5::read(&f("robomimic.hdf5"), &keys).unwrap();
    let names: Vec<String> = (0..11).map(|k| format!("demo_{k}")).collect();
    assert_eq!(r.demos, names);
    let lens: Vec<usize> = (0..11).map(|k| 2 + k % 3).collect();
    let ends: Vec<usize> = lens
        .iter()
        .scan(0, |s, l| {
            *s += l;
            Some(*s)
        })
        .collect();
    assert_eq!(r.buffer.episode_ends(), &ends[..]);
    let b = &r.buffer;
    assert_eq!(
        b.keys().collect::<Vec<_>>(),
        [
            "action",
            "agentview_image",
            "robot0_eef_pos",
            "robot0_gripper_qpos"
        ]
    );
    let act = b.get("action").unwrap();
    let eef = b.get("robot0_eef_pos").unwrap().as_f32().unwrap();
    let grip = b.get("robot0_gripper_qpos").unwrap().as_f32().unwrap();
    let img = b.get("agentview_image").unwrap();
    assert_eq!(act.shape(), &[ends[10], 7]);
    assert_eq!(img.shape(), &[ends[10], 84, 84, 3]);
    let px = img.as_u8().unwrap();
    for k in 0..11 {
        for (t, row) in b.episode_range(k).enumerate() {
            for j in 0..7 {
                assert_eq!(
                    act.as_f32().unwrap()[row * 7 + j],
                    (1000 * k + 10 * t + j) as f32
                );
            }
            for j in 0..3 {
                let want = (k as f64 + t as f64 / 10.0 + j as f64 / 100.0) as f32;
                assert_eq!(eef[row * 3 + j], want);
            }
            assert_eq!(grip[row * 2 + 1], -(k as f32) - t as f32 / 2.0 - 1.0);
            for (h, w, c) in [(0, 0, 0), (83, 83, 2), (10, 60, 1)] {
                assert_eq!(
                    px[((row * 84 + h) * 84 + w) * 3 + c],
                    ((13 * k + 7 * t + h + 2 * w + 3 * c) % 256) as u8
                );
            }
        }
    }
    assert_eq!(r.masks["valid"], ["demo_9", "demo_10"]);
    assert_eq!(r.masks["train"].len(), 9);
    assert_eq!(on(&r.episode_mask("valid").unwrap()), [9, 10]);
    assert!(err_text(r.episode_mask("test")).contains("mask/test"));
    let env: serde_json::Value = serde_json::from_str(r.env_args.as_deref().unwrap()).unwrap();
    assert_eq!(env["env_name"], "Lift");
    // a demo-level key
    let rw = robomimic_hdf5::read(&f("robomimic.hdf5"), &["rewards"]).unwrap();
    assert_eq!(rw.buffer.get("rewards").unwrap().shape(), &[ends[10]]);
}

#[test]
fn config_load_builds_train_and_val_sets() {
    let yaml = format!(
        "path: {}\nlayout: pusht_lowdim\nval_ratio: 0.34\nseed: 42\n",
        f("pusht.zarr").display()
    );
    let cfg: DatasetConfig = serde_yaml::from_str(&yaml).unwrap();
    let d = cfg
        .load(&lowdim_spec(), &SequenceConfig::new(4, 2, 3))
        .unwrap();
    assert_eq!(d.train.len() + d.val.len(), 15);
    assert_eq!(d.split, Split::new(3, 0.34, None, 42).unwrap());

    let spec = ObsSpec {
        cameras: vec![CameraSpec {
            name: "agentview_image".into(),
            height: 84,
            width: 84,
            crop: None,
            resize: None,
            resize_antialias: true,
            center_rounding: Default::default(),
        }],
        low_dim: vec![LowDimSpec {
            name: "robot0_eef_pos".into(),
            dim: 3,
        }],
        vision: None,
    };
    let yaml = format!("path: {}\n", f("robomimic.hdf5").display());
    let cfg: DatasetConfig = serde_yaml::from_str(&yaml).unwrap();
    let d = cfg
        .load(&spec, &SequenceConfig::new(4, 2, 3).with_obs_steps(2))
        .unwrap();
    assert_eq!(d.val.len(), 0);
    let b = d.train.batch(&[0]).unwrap();
    assert_eq!(b.obs["agentview_image"].shape, [1, 2, 3, 84, 84]);
    assert_eq!(b.action.shape, [1, 4, 7]);

    // normalizer input: every action row
    let t = d.buffer.rows_tensor("action", &Device::Cpu).unwrap();
    assert_eq!(t.dims(), [d.buffer.n_steps(), 7]);
    let a = Affine::fit(&t, NormMode::Limits).unwrap();
    let scale = a.scale.to_vec1::<f32>().unwrap();
    // column 0 runs from 0 (demo_0, t 0) to 10020 (demo_10, t 2)
    assert!((scale[0] - 2.0 / 10020.0).abs() < 1e-9);
}

#[test]
fn bad_zarr_datasets_name_the_file_and_the_key() {
    let e = err_text(replay_zarr::read(&f("pusht.zarr"), &["action", "nope"]));
    assert_names(&e, &["pusht.zarr", "data/nope", "keypoint"]);
    let e = err_text(replay_zarr::read(&f("bad_ragged.zarr"), &["action"]));
    assert_names(
        &e,
        &["bad_ragged.zarr", "meta/episode_ends", "ragged", "14", "15"],
    );
    let e = err_text(replay_zarr::read(&f("bad_unsorted.zarr"), &["action"]));
    assert_names(
        &e,
        &[
            "bad_unsorted.zarr",
            "meta/episode_ends",
            "not strictly increasing",
        ],
    );
    let e = err_text(replay_zarr::read(&f("bad_nan.zarr"), &["state", "action"]));
    assert_names(
        &e,
        &["bad_nan.zarr", "data/action", "NaN", "step 9", "element 1"],
    );
    let e = err_text(replay_zarr::read(
        &f("bad_lengths.zarr"),
        &["action", "state"],
    ));
    assert_names(
        &e,
        &["bad_lengths.zarr", "data/state", "different lengths", "14"],
    );
    let e = err_text(replay_zarr::read(&f("no_such.zarr"), &["action"]));
    assert_names(&e, &["no_such.zarr"]);
    // an observation spec naming a camera the zarr does not have
    let cfg: DatasetConfig =
        serde_yaml::from_str(&format!("path: {}\n", f("pusht.zarr").display())).unwrap();
    let e = err_text(cfg.load(
        &image_spec(96, 96, "wrist_image"),
        &SequenceConfig::new(4, 2, 3),
    ));
    assert_names(&e, &["pusht.zarr", "data/wrist_image"]);
    // a low-dim width the layout does not give
    let mut spec = lowdim_spec();
    spec.low_dim[0].dim = 18;
    let cfg: DatasetConfig = serde_yaml::from_str(&format!(
        "path: {}\nlayout: pusht_lowdim\n",
        f("pusht.zarr").display()
    ))
    .unwrap();
    let e = err_text(cfg.load(&spec, &SequenceConfig::new(4, 2, 3)));
    assert_names(&e, &["pusht.zarr", "`obs`", "20", "18"]);
}

#[test]
fn bad_robomimic_datasets_name_the_file_and_the_key() {
    let e = err_text(robomimic_hdf5::read(
        &f("robomimic.hdf5"),
        &["robot0_eye_in_hand_image"],
    ));
    assert_names(
        &e,
        &[
            "robomimic.hdf5",
            "camera",
            "data/demo_0/obs/robot0_eye_in_hand_image",
            "agentview_image",
        ],
    );
    let e = err_text(robomimic_hdf5::read(
        &f("robomimic_nan.hdf5"),
        &["robot0_eef_pos"],
    ));
    assert_names(
        &e,
        &[
            "robomimic_nan.hdf5",
            "data/demo_3/actions",
            "NaN",
            "step 1",
            "element 2",
        ],
    );
    let e = err_text(robomimic_hdf5::read(
        &f("robomimic_short.hdf5"),
        &["robot0_eef_pos"],
    ));
    assert_names(
        &e,
        &[
            "robomimic_short.hdf5",
            "data/demo_4/obs/robot0_eef_pos",
            "2 steps",
            "has 3",
        ],
    );
    let e = err_text(robomimic_hdf5::read(&f("pusht.zarr"), &[]));
    assert_names(&e, &["pusht.zarr"]);
}

/// A PushT-sized buffer built in memory.
fn synthetic(episodes: usize, len: usize, image: bool) -> Arc<ReplayBuffer> {
    let n = episodes * len;
    let mut arrays = std::collections::BTreeMap::new();
    let lin = |d: usize| (0..n * d).map(|i| i as f32 * 1e-3).collect::<Vec<_>>();
    if image {
        let px: Vec<u8> = (0..n * 96 * 96 * 3).map(|i| (i % 251) as u8).collect();
        arrays.insert(
            "image".to_string(),
            Arc::new(Array::from_u8(vec![n, 96, 96, 3], px).unwrap()),
        );
        arrays.insert(
            "agent_pos".to_string(),
            Arc::new(Array::from_f32(vec![n, 2], lin(2)).unwrap()),
        );
    } else {
        arrays.insert(
            "obs".to_string(),
            Arc::new(Array::from_f32(vec![n, 20], lin(20)).unwrap()),
        );
    }
    arrays.insert(
        "action".to_string(),
        Arc::new(Array::from_f32(vec![n, 2], lin(2)).unwrap()),
    );
    let ends = (1..=episodes).map(|e| e * len).collect();
    Arc::new(ReplayBuffer::new("synthetic", arrays, ends).unwrap())
}

fn samples_per_s(ds: &SequenceDataset, batch: usize, min_samples: usize) -> f64 {
    let mut b = mtdp::dataset::Batch::default();
    let mut done = 0;
    let mut epoch = 0;
    let t0 = Instant::now();
    while done < min_samples {
        let plan = EpochPlan::new(ds.len(), batch, Some((0, epoch)), true);
        for i in 0..plan.n_batches() {
            ds.gather(plan.batch(i), &mut b).unwrap();
            done += b.len();
            if done >= min_samples {
                break;
            }
        }
        epoch += 1;
    }
    done as f64 / t0.elapsed().as_secs_f64()
}

#[test]
fn batch_throughput() {
    // PushT lowdim: 206 episodes of 125 steps, horizon 16, To 2, Ta 8, batch 256
    let ds = SequenceDataset::new(
        synthetic(206, 125, false),
        &SequenceConfig::new(16, 2, 8),
        &[true; 206],
    )
    .unwrap();
    let low = samples_per_s(&ds, 256, 200_000);
    // PushT image (96x96): 16 episodes, batch 64, the To = 2 observation steps / all 16 steps
    let img = synthetic(16, 125, true);
    let ds2 = SequenceDataset::new(
        img.clone(),
        &SequenceConfig::new(16, 2, 8).with_obs_steps(2),
        &[true; 16],
    )
    .unwrap();
    let im2 = samples_per_s(&ds2, 64, 3_000);
    let ds16 = SequenceDataset::new(img, &SequenceConfig::new(16, 2, 8), &[true; 16]).unwrap();
    let im16 = samples_per_s(&ds16, 64, 2_000);
    println!(
        "batch throughput: lowdim B=256 {low:.0} samples/s; image B=64 To=2 {im2:.0} samples/s, \
         all 16 steps {im16:.0} samples/s"
    );
    assert!(low > 20_000.0, "lowdim batches at {low:.0} samples/s");
    assert!(im2 > 500.0, "image batches at {im2:.0} samples/s");
}

#[test]
fn fields_layout_concatenates_robomimic_keys() {
    // diffusion_policy's robomimic lowdim datasets concatenate obs keys into one `obs` vector
    let yaml = format!(
        "path: {}\nformat: robomimic_hdf5\nlayout:\n  fields:\n    - name: obs\n      parts:\n        \
         - {{key: robot0_eef_pos}}\n        - {{key: robot0_gripper_qpos, cols: [1, 2]}}\n",
        f("robomimic.hdf5").display()
    );
    let cfg: DatasetConfig = serde_yaml::from_str(&yaml).unwrap();
    let spec = ObsSpec {
        low_dim: vec![LowDimSpec {
            name: "obs".into(),
            dim: 4,
        }],
        ..Default::default()
    };
    let d = cfg.load(&spec, &SequenceConfig::new(2, 1, 1)).unwrap();
    let obs = d.buffer.get("obs").unwrap();
    assert_eq!(obs.shape(), &[d.buffer.n_steps(), 4]);
    // demo_1, step 1 is row 3 (demo_0 has 2 steps)
    let row = &obs.as_f32().unwrap()[3 * 4..4 * 4];
    assert_eq!(row, [1.1, 1.11, 1.12, -1.0 - 0.5 - 1.0]);
    // horizon 2, no padding: demo k gives T - 1 windows
    assert_eq!(d.train.len(), (0..11).map(|k| 1 + k % 3).sum::<usize>());
}

#[test]
fn layout_names_round_trip_and_unknown_ones_are_named() {
    for l in [Layout::Keys, Layout::PushtLowdim, Layout::PushtImage] {
        let y = serde_yaml::to_string(&l).unwrap();
        assert_eq!(serde_yaml::from_str::<Layout>(&y).unwrap(), l);
    }
    let e = serde_yaml::from_str::<Layout>("pusht_lowdimm")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("pusht_lowdimm") && e.contains("pusht_image"),
        "{e}"
    );
}

#[test]
fn normalizer_is_fitted_on_every_step() {
    let spec = image_spec(96, 96, "image");
    let view = View::new(&Layout::PushtImage, &spec, None).unwrap();
    let b = view.apply(&pusht(&view.source_keys())).unwrap();
    let n = b.fit_normalizer(NormMode::Limits).unwrap();
    assert_eq!(
        n.params.keys().collect::<Vec<_>>(),
        ["action", "agent_pos", "image"]
    );
    // action column 0 is 10 i + 0.5 for i in 0..15: [0.5, 140.5] -> [-1, 1]
    let a = n.get("action").unwrap();
    let (scale, offset) = (
        a.scale.to_vec1::<f32>().unwrap(),
        a.offset.to_vec1::<f32>().unwrap(),
    );
    assert!((scale[0] - 2.0 / 140.0).abs() < 1e-7);
    assert!((offset[0] - (-1.0 - 0.5 / 70.0)).abs() < 1e-6);
    // agent_pos column 1 is i + 0.1: [0.1, 14.1]
    let p = n.get("agent_pos").unwrap().scale.to_vec1::<f32>().unwrap();
    assert!((p[1] - 2.0 / 14.0).abs() < 1e-6);
    assert_eq!(
        n.get("image").unwrap().scale.to_vec1::<f32>().unwrap(),
        [2.0]
    );
}
