//! The datasets as the libraries publish them, read with the Rust readers: diffusion_policy's own
//! PushT replay zarr (`data/img` stored as FLOAT32 holding 0..255) and robomimic's released HDF5
//! layout (`obs/<camera>_image`, `obs/object`, `mask/*` as fixed- and variable-length byte
//! strings, a long `env_args`). `tests/py/make_published_datasets.py` writes the files with zarr
//! v2 / h5py / numpy (its docstring lists them).
//!
//! The interpreter is `$MTDP_PYTHON`, else `<repo>/.venv/bin/python` (made by `make setup`); the
//! tests fail, saying so, when neither has `zarr<3`, `h5py` and `numpy`.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use mtdp::config::{CameraSpec, LowDimSpec, ObsSpec};
use mtdp::dataset::{
    replay_zarr, robomimic_hdf5, DatasetConfig, ReadOptions, ReplayBuffer, SequenceConfig,
};
use mtdp::normalizer::NormMode;

const ENDS: [usize; 3] = [5, 8, 15];
const SIZE: usize = 16;

mod py_files;

use py_files::{assert_names, err_text};

/// The files, written once per test run.
fn files() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        py_files::write_files("make_published_datasets.py", "published_dataset_files")
    })
}

fn f(name: &str) -> PathBuf {
    files().join(name)
}

const PUSHT_KEYS: [&str; 5] = ["img", "state", "keypoint", "action", "n_contacts"];

fn zarr_with(name: &str, opts: &ReadOptions) -> mtdp::Result<ReplayBuffer> {
    replay_zarr::read_with(&f(name), &PUSHT_KEYS, opts)
}

fn img_camera() -> ReadOptions {
    ReadOptions::with_cameras(&["img"])
}

/// Every array of `a` equals the same array of `b`, bit for bit.
fn assert_same_buffers(a: &ReplayBuffer, b: &ReplayBuffer) {
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    assert_eq!(a.episode_ends(), b.episode_ends());
    for k in a.keys() {
        assert_eq!(
            a.get(k).unwrap(),
            b.get(k).unwrap(),
            "array `{k}` differs ({} vs {})",
            a.source().display(),
            b.source().display()
        );
    }
}

#[test]
fn float32_pusht_frames_read_as_the_uint8_frames() {
    let u8s = zarr_with("pusht_u8.zarr", &img_camera()).unwrap();
    let img = u8s.get("img").unwrap();
    assert!(img.is_image());
    assert_eq!(img.shape(), &[15, SIZE, SIZE, 3]);
    assert_eq!(u8s.episode_ends(), &ENDS);
    assert_eq!(u8s.get("n_contacts").unwrap().shape(), &[15, 1]);
    // float32 and float64 frames, in pieces of one chunk (4 steps: the budget is below one
    // chunk), of two chunks, of a budget that is no multiple of a chunk, and by default
    let row = SIZE * SIZE * 3;
    for piece_bytes in [1, 2 * 4 * row * 4, 5 * row * 4 + 3, 64 << 20] {
        let opts = ReadOptions {
            piece_bytes,
            ..img_camera()
        };
        for name in ["pusht_f32.zarr", "pusht_f64.zarr"] {
            let b = zarr_with(name, &opts).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_same_buffers(&b, &u8s);
        }
    }
    // not a camera: the floats stay floats (a plain read is unchanged)
    let plain = replay_zarr::read(&f("pusht_f32.zarr"), &["img"]).unwrap();
    assert!(plain.get("img").unwrap().as_f32().is_some());
    let px = u8s.get("img").unwrap().as_u8().unwrap();
    let fl = plain.get("img").unwrap().as_f32().unwrap();
    assert!(px.iter().zip(fl).all(|(&b, &x)| f32::from(b) == x));
}

#[test]
fn float_frames_round_half_to_even_like_numpy_rint() {
    let halves = zarr_with("pusht_halves_f32.zarr", &img_camera()).unwrap();
    let rint = zarr_with("pusht_halves_rint_u8.zarr", &img_camera()).unwrap();
    assert_same_buffers(&halves, &rint);
    // both roundings of .5 occur (to the even neighbour, up and down)
    let raw = replay_zarr::read(&f("pusht_halves_f32.zarr"), &["img"]).unwrap();
    let x = raw.get("img").unwrap().as_f32().unwrap();
    let r = rint.get("img").unwrap().as_u8().unwrap();
    let (mut down, mut up) = (0, 0);
    for (&v, &b) in x.iter().zip(r) {
        if v.fract() == 0.5 {
            if f32::from(b) < v {
                down += 1
            } else {
                up += 1
            }
            assert_eq!(b % 2, 0, "{v} -> {b}");
        }
    }
    assert!(down > 0 && up > 0, "{down} {up}");
}

#[test]
fn bad_float_frames_are_refused_with_the_key_value_and_index() {
    let cases: [(&str, &[&str]); 6] = [
        (
            "pusht_unit.zarr",
            &[
                "data/img",
                "float32",
                "maximum 1",
                "[0, 1]",
                "multiply by 255",
            ],
        ),
        (
            "pusht_over.zarr",
            &[
                "data/img",
                "256",
                "[9, 2, 3, 1]",
                "step 9",
                "outside [0, 255]",
            ],
        ),
        (
            "pusht_neg.zarr",
            &[
                "data/img",
                "-1",
                "[0, 15, 0, 2]",
                "step 0",
                "outside [0, 255]",
            ],
        ),
        (
            "pusht_nan.zarr",
            &[
                "data/img",
                "non-finite value (NaN)",
                "[14, 0, 7, 0]",
                "step 14",
            ],
        ),
        (
            "pusht_inf.zarr",
            &["data/img", "non-finite value (inf)", "[3, 3, 3, 0]"],
        ),
        (
            "pusht_int16.zarr",
            &["data/img", "int16", "uint8 frames, or float32"],
        ),
    ];
    for (name, want) in cases {
        for piece_bytes in [1, 64 << 20] {
            let opts = ReadOptions {
                piece_bytes,
                ..img_camera()
            };
            let e = err_text(zarr_with(name, &opts));
            assert_names(&e, want);
            assert_names(&e, &[name]);
        }
    }
    // a camera key that is not frames
    let e = err_text(replay_zarr::read_with(
        &f("pusht_f32.zarr"),
        &["state"],
        &ReadOptions::with_cameras(&["state"]),
    ));
    assert_names(
        &e,
        &["data/state", "shape [15, 5]", "(steps, height, width, 3)"],
    );
}

fn pusht_image_spec() -> ObsSpec {
    ObsSpec {
        cameras: vec![CameraSpec::new("image", SIZE, SIZE, None)],
        low_dim: vec![LowDimSpec {
            name: "agent_pos".into(),
            dim: 2,
        }],
        vision: None,
    }
}

#[test]
fn training_configs_load_float32_zarr_frames_like_uint8_ones() {
    let load = |name: &str| {
        let cfg: DatasetConfig = serde_yaml::from_str(&format!(
            "path: {}\nlayout: pusht_image\nval_ratio: 0.34\nseed: 42\n",
            f(name).display()
        ))
        .unwrap();
        cfg.load(
            &pusht_image_spec(),
            &SequenceConfig::new(4, 2, 3).with_obs_steps(2),
        )
    };
    let a = load("pusht_f32.zarr").unwrap();
    let b = load("pusht_u8.zarr").unwrap();
    assert_same_buffers(&a.buffer, &b.buffer);
    assert!(a.buffer.get("image").unwrap().is_image());
    assert_eq!(a.split, b.split);
    let idx: Vec<usize> = (0..a.train.len()).collect();
    let (ba, bb) = (a.train.batch(&idx).unwrap(), b.train.batch(&idx).unwrap());
    assert_eq!(ba.obs["image"].shape, [idx.len(), 2, 3, SIZE, SIZE]);
    assert_eq!(ba.obs["image"].data, bb.obs["image"].data);
    assert_eq!(ba.action.data, bb.action.data);
    // the camera gets the fixed image normalizer, not one fitted on 0..255 floats
    let na = a.buffer.fit_normalizer(NormMode::Limits).unwrap();
    let nb = b.buffer.fit_normalizer(NormMode::Limits).unwrap();
    for k in ["image", "agent_pos", "action"] {
        let (x, y) = (na.get(k).unwrap(), nb.get(k).unwrap());
        let v = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v(&x.scale), v(&y.scale), "{k}");
        assert_eq!(v(&x.offset), v(&y.offset), "{k}");
    }
    // a [0, 1] copy is refused through the config too, naming the key
    let e = err_text(load("pusht_unit.zarr"));
    assert_names(&e, &["pusht_unit.zarr", "data/img", "[0, 1]"]);
}

const ROBOMIMIC_KEYS: [&str; 6] = [
    "agentview_image",
    "robot0_eye_in_hand_image",
    "object",
    "robot0_eef_pos",
    "robot0_eef_quat",
    "robot0_gripper_qpos",
];

fn robomimic(name: &str) -> robomimic_hdf5::Robomimic {
    let opts = ReadOptions::with_cameras(&["agentview_image", "robot0_eye_in_hand_image"]);
    robomimic_hdf5::read_with(&f(name), &ROBOMIMIC_KEYS, &opts)
        .unwrap_or_else(|e| panic!("{name}: {e}"))
}

#[test]
fn robomimic_released_layout_with_both_mask_string_kinds() {
    let lens: Vec<usize> = (0..11).map(|k| 2 + k % 3).collect();
    let total: usize = lens.iter().sum();
    let names: Vec<String> = (0..11).map(|k| format!("demo_{k}")).collect();
    let fixed = robomimic("robomimic_fixed.hdf5");
    assert_eq!(fixed.demos, names);
    let b = &fixed.buffer;
    assert_eq!(b.n_steps(), total);
    for cam in ["agentview_image", "robot0_eye_in_hand_image"] {
        let a = b.get(cam).unwrap();
        assert!(a.is_image(), "{cam}");
        assert_eq!(a.shape(), &[total, SIZE, SIZE, 3]);
    }
    assert_eq!(b.get("object").unwrap().shape(), &[total, 10]);
    assert_eq!(b.get("action").unwrap().shape(), &[total, 7]);
    // masks: `|S8` strings, null padded
    let train: Vec<String> = names[..10].to_vec();
    assert_eq!(fixed.masks["train"], train);
    assert_eq!(fixed.masks["valid"], ["demo_10"]);
    assert_eq!(fixed.masks["20_percent"], ["demo_0", "demo_1"]);
    let valid = fixed.episode_mask("valid").unwrap();
    assert_eq!(valid.iter().filter(|&&v| v).count(), 1);
    assert!(valid[10]);
    let env = fixed.env_meta().unwrap().unwrap();
    assert_eq!(env["env_name"], "Lift");
    assert_eq!(env["env_kwargs"]["controller_configs"]["type"], "OSC_POSE");
    assert!(fixed.env_args.as_deref().unwrap().len() > 1024);

    // variable-length UTF-8 masks; variable-length ASCII masks with a fixed-length env_args
    // and float32 agentview frames: the same buffer, masks and environment
    for name in ["robomimic_vlen.hdf5", "robomimic_vlen_ascii.hdf5"] {
        let r = robomimic(name);
        assert_eq!(r.demos, fixed.demos, "{name}");
        assert_eq!(r.masks, fixed.masks, "{name}");
        assert_eq!(r.env_meta().unwrap(), Some(env.clone()), "{name}");
        assert_same_buffers(&r.buffer, &fixed.buffer);
        assert_eq!(r.episode_mask("train").unwrap()[..10], [true; 10]);
    }
    // the float copy read without the camera option stays floats
    let plain =
        robomimic_hdf5::read(&f("robomimic_vlen_ascii.hdf5"), &["agentview_image"]).unwrap();
    assert!(plain
        .buffer
        .get("agentview_image")
        .unwrap()
        .as_f32()
        .is_some());
}

#[test]
fn robomimic_training_config_loads_and_refuses_unit_scaled_frames() {
    let spec = ObsSpec {
        cameras: ["agentview_image", "robot0_eye_in_hand_image"]
            .iter()
            .map(|c| CameraSpec::new(*c, SIZE, SIZE, None))
            .collect(),
        low_dim: vec![
            LowDimSpec {
                name: "robot0_eef_pos".into(),
                dim: 3,
            },
            LowDimSpec {
                name: "object".into(),
                dim: 10,
            },
        ],
        vision: None,
    };
    let load = |name: &str| {
        let cfg: DatasetConfig =
            serde_yaml::from_str(&format!("path: {}\nlayout: keys\n", f(name).display())).unwrap();
        cfg.load(&spec, &SequenceConfig::new(4, 2, 3).with_obs_steps(2))
    };
    let a = load("robomimic_fixed.hdf5").unwrap();
    let b = load("robomimic_vlen_ascii.hdf5").unwrap();
    assert_same_buffers(&a.buffer, &b.buffer);
    let batch = a.train.batch(&[0, 1]).unwrap();
    assert_eq!(batch.obs["agentview_image"].shape, [2, 2, 3, SIZE, SIZE]);
    assert_eq!(batch.obs["object"].shape, [2, 2, 10]);
    let e = err_text(load("robomimic_unit.hdf5"));
    assert_names(
        &e,
        &[
            "robomimic_unit.hdf5",
            "data/demo_0/obs/agentview_image",
            "maximum 1",
            "multiply by 255",
        ],
    );
}
