//! The fuzz targets: every input the node or the CLI reads from outside.
//!
//! - `cdr_<type>`: a DDS payload (4-byte encapsulation header, then CDR little or big endian)
//!   of every message type in `msg_bridge::msg`, decoded as RustDDS / ros2-client do; a decoded
//!   value is encoded again (the re-encoding must be stable), and images, joint states and
//!   multi-arrays go through the conversions the node applies (`msg_bridge::convert`).
//! - `checkpoint`: a whole safetensors checkpoint file ([`Checkpoint::from_bytes`]).
//! - `checkpoint_config`: the `mtdp.config` JSON of a checkpoint (wrapped into a valid file with
//!   normalizer statistics but no network weights); an accepted config goes on to build the
//!   policy ([`Policy::from_checkpoint`], as the node does after loading), which must fail
//!   cleanly, listing the missing weights.
//! - `ckpt_zip`: a whole diffusion_policy `.ckpt` (zip + pickle, [`import_dp_bytes`]).
//! - `ckpt_pickle`: the `data.pkl` of a `.ckpt` ([`Pickle::parse`], [`omegaconf::to_json`] of
//!   its `cfg`, [`mapping::policy_config`] against the fixtures' weight shapes).
//! - `ckpt_pickle_zip`: that pickle zipped with the fixture's storages, then imported
//!   (tensor records with mutated sizes, strides, offsets and storage keys).
//! - `ros_args`: the command line (`--ros-args ...`, arguments split at NUL bytes).
//! - `params_file`: a YAML parameter file ([`parse_params_yaml`] and
//!   `NodeParams::from_raw`).

use std::collections::{BTreeMap, HashMap};
use std::io::{Cursor, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use candle_core::{Device, Tensor};
use msg_bridge::convert::{image_to_chw, lowdim_from_joint_state, lowdim_from_multiarray};
use msg_bridge::msg::builtin_interfaces::{Duration, Time};
use msg_bridge::msg::diagnostic_msgs::{DiagnosticArray, DiagnosticStatus, KeyValue};
use msg_bridge::msg::rosgraph_msgs::Clock;
use msg_bridge::msg::sensor_msgs::{Image, JointState};
use msg_bridge::msg::std_msgs::{Float32MultiArray, Header, MultiArrayDimension, MultiArrayLayout};
use msg_bridge::msg::std_srvs::{TriggerRequest, TriggerResponse};
use msg_bridge::msg::trajectory_msgs::{JointTrajectory, JointTrajectoryPoint};
use mtdp::checkpoint::{varmap_tensors, Checkpoint, FORMAT};
use mtdp::import_dp::pickle::Pickle;
use mtdp::import_dp::{import_dp_bytes, import_dp_checkpoint, mapping, omegaconf};
use mtdp::normalizer::{Affine, LinearNormalizer};
use mtdp::policy::Policy;
use mtdp::ros::args::{parse_args, parse_params_yaml, resolve_name, ParamSource};
use mtdp::ros::params::NodeParams;
use rand::rngs::StdRng;
use rand::Rng;
use rustdds::serialization::{deserialize_from_cdr_with_rep_id, to_writer_with_rep_id};
use rustdds::RepresentationIdentifier as Rep;
use serde::de::DeserializeOwned;
use serde::Serialize;

use super::Target;

/// Every target name, in run order.
pub const NAMES: &[&str] = &[
    "cdr_header",
    "cdr_image",
    "cdr_joint_state",
    "cdr_float32_multiarray",
    "cdr_joint_trajectory",
    "cdr_diagnostic_array",
    "cdr_trigger_request",
    "cdr_trigger_response",
    "cdr_clock",
    "checkpoint",
    "checkpoint_config",
    "ckpt_zip",
    "ckpt_pickle",
    "ckpt_pickle_zip",
    "ros_args",
    "params_file",
];

/// Builds the target `name` (reading fixtures as needed).
pub fn build(name: &str) -> Result<Target, String> {
    let Some(&name) = NAMES.iter().find(|n| **n == name) else {
        return Err(format!(
            "unknown fuzz target `{name}` (targets: {})",
            NAMES.join(", ")
        ));
    };
    Ok(match name {
        "cdr_header" => cdr_target::<Header>(name, headers(), |_| true),
        "cdr_image" => cdr_target(name, images(), convert_image),
        "cdr_joint_state" => cdr_target(name, joint_states(), convert_joint_state),
        "cdr_float32_multiarray" => cdr_target(name, multiarrays(), convert_multiarray),
        "cdr_joint_trajectory" => cdr_target(name, trajectories(), |_| true),
        "cdr_diagnostic_array" => cdr_target(name, diagnostics(), |d: &DiagnosticArray| {
            d.status
                .iter()
                .all(|s| s.value("k").is_some() || s.values.is_empty())
        }),
        "cdr_trigger_request" => cdr_target(
            name,
            vec![
                TriggerRequest::default(),
                TriggerRequest {
                    structure_needs_at_least_one_member: 7,
                },
            ],
            |_| true,
        ),
        "cdr_trigger_response" => cdr_target(
            name,
            vec![
                TriggerResponse::default(),
                TriggerResponse {
                    success: true,
                    message: "observation history cleared".into(),
                },
            ],
            |_| true,
        ),
        "cdr_clock" => cdr_target(
            name,
            vec![
                Clock::default(),
                Clock {
                    clock: Time {
                        sec: 1234,
                        nanosec: 500_000_000,
                    },
                },
            ],
            |c: &Clock| {
                let _ = c.clock.as_nanos();
                c.clock.as_secs_f64().is_finite()
            },
        ),
        "checkpoint" => checkpoint_target()?,
        "checkpoint_config" => checkpoint_config_target()?,
        "ckpt_zip" => ckpt_zip_target()?,
        "ckpt_pickle" => ckpt_pickle_target()?,
        "ckpt_pickle_zip" => ckpt_pickle_zip_target()?,
        "ros_args" => ros_args_target(),
        "params_file" => params_file_target()?,
        other => return Err(format!("fuzz target `{other}` is listed but not built")),
    })
}

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn read(path: &Path) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))
}

fn tokens(list: &[&str]) -> Vec<Vec<u8>> {
    list.iter().map(|s| s.as_bytes().to_vec()).collect()
}

// ------------------------------------------------------------------------------------------
// CDR messages.

/// A DDS serialized payload: representation identifier, options, then the CDR body.
fn payload<T: Serialize>(v: &T, rep: Rep) -> Vec<u8> {
    let mut out = rep.to_bytes().to_vec();
    out.extend_from_slice(&[0, 0]);
    to_writer_with_rep_id(&mut out, v, rep).expect("a seed message serializes");
    out
}

/// Decodes a payload as RustDDS does for a no-key topic with `CDRDeserializerAdapter`.
fn decode<T: DeserializeOwned>(input: &[u8]) -> Option<(T, Rep)> {
    let rep = Rep::from_bytes(input.get(..2)?).ok()?;
    if ![Rep::CDR_LE, Rep::CDR_BE, Rep::PL_CDR_LE].contains(&rep) {
        return None;
    }
    let body = input.get(4..)?;
    deserialize_from_cdr_with_rep_id::<T>(body, rep)
        .ok()
        .map(|(v, _)| (v, rep))
}

/// A target decoding `T` payloads (seeds: each message in both byte orders), re-encoding what
/// decodes and applying `after` (the node's conversions); `after`'s result is "accepted".
fn cdr_target<T: Serialize + DeserializeOwned + 'static>(
    name: &'static str,
    seeds: Vec<T>,
    after: fn(&T) -> bool,
) -> Target {
    let mut bytes = vec![];
    for s in &seeds {
        bytes.push(payload(s, Rep::CDR_LE));
        bytes.push(payload(s, Rep::CDR_BE));
    }
    Target {
        name,
        seeds: bytes,
        dict: vec![
            vec![0, 1, 0, 0],
            vec![0, 0, 0, 0],
            vec![0, 3, 0, 0],
            b"rgb8\0".to_vec(),
            b"mono8\0".to_vec(),
            b"bgra8\0".to_vec(),
        ],
        max_len: 1 << 16,
        text: false,
        smoke_iters: 10_000,
        custom: None,
        run: Box::new(move |input| {
            let Some((v, rep)) = decode::<T>(input) else {
                return false;
            };
            // encode(decode(encode(v))) must give the same bytes as encode(v)
            let mut a = vec![];
            to_writer_with_rep_id(&mut a, &v, rep).expect("a decoded message re-encodes");
            let (back, _) = deserialize_from_cdr_with_rep_id::<T>(&a, rep)
                .expect("a re-encoded message decodes");
            let mut b = vec![];
            to_writer_with_rep_id(&mut b, &back, rep).expect("a decoded message re-encodes");
            assert_eq!(a, b, "re-encoding a decoded message is not stable");
            after(&v)
        }),
    }
}

fn header() -> Header {
    Header {
        stamp: Time {
            sec: 17,
            nanosec: 250_000_000,
        },
        frame_id: "camera_top".into(),
    }
}

fn headers() -> Vec<Header> {
    vec![
        Header::default(),
        header(),
        Header {
            stamp: Time {
                sec: -1,
                nanosec: 999_999_999,
            },
            frame_id: "ü/base_link".into(),
        },
    ]
}

fn image(w: u32, h: u32, encoding: &str, bpp: u32, pad: u32) -> Image {
    let step = w * bpp + pad;
    Image {
        header: header(),
        height: h,
        width: w,
        encoding: encoding.into(),
        is_bigendian: 0,
        step,
        data: (0..step * h).map(|i| (i * 37 % 251) as u8).collect(),
    }
}

fn images() -> Vec<Image> {
    vec![
        image(4, 3, "rgb8", 3, 0),
        image(2, 2, "mono8", 1, 3),
        image(8, 6, "bgra8", 4, 4),
        image(1, 1, "rgba8", 4, 0),
        image(5, 7, "bgr8", 3, 1),
        image(64, 64, "rgb8", 3, 0),
    ]
}

/// What the node does with a camera message: resize to the policy's image size.
fn convert_image(img: &Image) -> bool {
    let mut ok = false;
    for (h, w) in [(64, 64), (84, 96), (3, 1)] {
        ok |= image_to_chw(img, h, w).is_ok();
    }
    // a source of the target size takes the exact-copy path
    let (h, w) = (img.height as usize, img.width as usize);
    if h * w <= 1 << 16 {
        ok |= image_to_chw(img, h, w).is_ok();
    }
    ok
}

fn joint_states() -> Vec<JointState> {
    vec![
        JointState {
            header: header(),
            name: vec!["agent_x".into(), "agent_y".into()],
            position: vec![0.25, -3.5],
            velocity: vec![],
            effort: vec![],
        },
        JointState {
            header: Header::default(),
            name: vec!["a".into(), "bb".into(), "ccc".into()],
            position: vec![1.0, 2.0, 3.0],
            velocity: vec![0.1, 0.2, 0.3],
            effort: vec![f64::MAX, f64::MIN_POSITIVE, 0.0],
        },
        JointState {
            header: header(),
            name: (0..20).map(|i| format!("kp{i}")).collect(),
            position: (0..20).map(|i| i as f64 * 0.5).collect(),
            velocity: vec![],
            effort: vec![],
        },
    ]
}

fn convert_joint_state(js: &JointState) -> bool {
    let by_name: Vec<String> = vec!["agent_x".into(), "agent_y".into()];
    let mut ok = lowdim_from_joint_state(js, &by_name, 2).is_ok();
    ok |= lowdim_from_joint_state(js, &[], js.position.len()).is_ok();
    ok |= lowdim_from_joint_state(js, &[], 20).is_ok();
    ok |= lowdim_from_joint_state(js, &js.name, js.name.len()).is_ok();
    ok
}

fn multiarrays() -> Vec<Float32MultiArray> {
    vec![
        Float32MultiArray {
            layout: MultiArrayLayout {
                dim: vec![MultiArrayDimension {
                    label: "obs".into(),
                    size: 20,
                    stride: 20,
                }],
                data_offset: 0,
            },
            data: (0..20).map(|i| i as f32).collect(),
        },
        Float32MultiArray {
            layout: MultiArrayLayout {
                dim: vec![],
                data_offset: 1,
            },
            data: vec![9.0, 1.0, 2.0],
        },
    ]
}

fn convert_multiarray(m: &Float32MultiArray) -> bool {
    let mut ok = false;
    for dim in [2, 20, m.data.len()] {
        ok |= lowdim_from_multiarray(m, dim).is_ok();
    }
    ok
}

fn trajectories() -> Vec<JointTrajectory> {
    vec![
        JointTrajectory::default(),
        JointTrajectory {
            header: header(),
            joint_names: vec!["action_x".into(), "action_y".into()],
            points: (0..8)
                .map(|i| JointTrajectoryPoint {
                    positions: vec![i as f64, -(i as f64)],
                    velocities: vec![],
                    accelerations: vec![0.5],
                    effort: vec![],
                    time_from_start: Duration::from_secs_f64(i as f64 * 0.1),
                })
                .collect(),
        },
    ]
}

fn diagnostics() -> Vec<DiagnosticArray> {
    vec![
        DiagnosticArray::default(),
        DiagnosticArray {
            header: header(),
            status: vec![
                DiagnosticStatus {
                    level: DiagnosticStatus::WARN,
                    name: "mtdp_node: policy".into(),
                    message: "stale observation".into(),
                    hardware_id: "".into(),
                    values: vec![
                        KeyValue {
                            key: "k".into(),
                            value: "v".into(),
                        },
                        KeyValue {
                            key: "latency_ms".into(),
                            value: "12.5".into(),
                        },
                    ],
                },
                DiagnosticStatus::default(),
            ],
        },
    ]
}

// ------------------------------------------------------------------------------------------
// Checkpoints (safetensors).

fn tiny_normalizer(cfg: &mtdp::config::PolicyConfig) -> LinearNormalizer {
    let dev = Device::Cpu;
    let mut norm = LinearNormalizer::default();
    norm.insert(
        "action",
        Affine::identity(cfg.action_dim, &dev).expect("identity normalizer"),
    );
    for l in &cfg.obs.low_dim {
        norm.insert(
            l.name.clone(),
            Affine::identity(l.dim, &dev).expect("identity normalizer"),
        );
    }
    norm
}

/// Tiny valid checkpoints, written by the project's own code.
fn tiny_checkpoints() -> Result<Vec<(String, Vec<u8>)>, String> {
    let dir = std::env::temp_dir().join(format!("mtdp_fuzz_ckpt_{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let mut out = vec![];
    for model in ["mtdp", "dp_transformer", "dp_unet"] {
        let cfg = mtdp::presets::policy_config("tiny", model).map_err(|e| e.to_string())?;
        let norm = tiny_normalizer(&cfg);
        let (policy, varmap) = Policy::init_trainable(cfg.clone(), norm, 0, &Device::Cpu)
            .map_err(|e| e.to_string())?;
        let p = dir.join(format!("{model}.safetensors"));
        let weights = varmap_tensors(&varmap).map_err(|e| e.to_string())?;
        policy
            .save(&p, weights, &BTreeMap::new())
            .map_err(|e| e.to_string())?;
        let json = serde_json::to_string(&cfg).map_err(|e| e.to_string())?;
        out.push((json, read(&p)?));
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(out)
}

/// A safetensors file with `metadata` and `tensors` (name, dtype, shape, raw bytes).
fn safetensors_bytes(
    metadata: &HashMap<String, String>,
    tensors: &[(String, safetensors::Dtype, Vec<usize>, Vec<u8>)],
) -> Result<Vec<u8>, String> {
    let views = tensors
        .iter()
        .map(|(n, dt, shape, data)| {
            safetensors::tensor::TensorView::new(*dt, shape.clone(), data)
                .map(|v| (n.clone(), v))
                .map_err(|e| e.to_string())
        })
        .collect::<Result<Vec<_>, _>>()?;
    safetensors::tensor::serialize(views, Some(metadata.clone())).map_err(|e| e.to_string())
}

fn checkpoint_meta(config_json: &str) -> HashMap<String, String> {
    HashMap::from([
        ("mtdp.format".to_string(), FORMAT.to_string()),
        ("mtdp.config".to_string(), config_json.to_string()),
    ])
}

/// Edits the JSON header of a safetensors file as text (numbers, tokens), keeping its length
/// prefix right, so that mutations reach the header's values rather than its framing.
fn mutate_safetensors_header(d: &mut Vec<u8>, rng: &mut StdRng) {
    static DICT: OnceLock<Vec<Vec<u8>>> = OnceLock::new();
    let dict = DICT.get_or_init(|| {
        tokens(&[
            "\"dtype\":\"F32\"",
            "\"dtype\":\"F16\"",
            "\"dtype\":\"BF16\"",
            "\"dtype\":\"I64\"",
            "\"dtype\":\"U8\"",
            "\"dtype\":\"BOOL\"",
            "\"dtype\":\"F8_E4M3\"",
            "\"shape\":[",
            "\"data_offsets\":[",
            "\"__metadata__\":{",
            "\\\"horizon\\\":",
            "\\\"n_layer\\\":",
            "\\\"dim\\\":",
            "18446744073709551615",
            "4294967296",
            ",",
            "]",
            "}",
        ])
    });
    let Some(n) = d
        .get(..8)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(u64::from_le_bytes)
        .and_then(|n| usize::try_from(n).ok())
        .filter(|n| *n <= d.len() - 8)
    else {
        return;
    };
    let mut header = d[8..8 + n].to_vec();
    super::Mutator::mutate_text(&mut header, dict, rng);
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&header);
    out.extend_from_slice(&d[8 + n..]);
    *d = out;
}

fn checkpoint_target() -> Result<Target, String> {
    let tiny = tiny_checkpoints()?;
    let mut seeds: Vec<Vec<u8>> = tiny.iter().map(|(_, b)| b.clone()).collect();
    // small files with every dtype the loader converts, so most mutations hit the header
    use safetensors::Dtype as D;
    let tensors = vec![
        (
            "normalizer.params_dict.action.scale".to_string(),
            D::F32,
            vec![2],
            vec![0u8; 8],
        ),
        (
            "normalizer.params_dict.action.offset".to_string(),
            D::F16,
            vec![2],
            vec![0u8; 4],
        ),
        ("model.x".to_string(), D::BF16, vec![2, 1], vec![0u8; 4]),
        ("model.y".to_string(), D::F64, vec![1], vec![0u8; 8]),
        ("model.z".to_string(), D::I64, vec![1, 1, 1], vec![0u8; 8]),
        ("model.w".to_string(), D::U8, vec![3], vec![1u8, 2, 3]),
        ("model.e".to_string(), D::F32, vec![0, 4], vec![]),
    ];
    seeds.push(safetensors_bytes(&checkpoint_meta(&tiny[0].0), &tensors)?);
    seeds.push(safetensors_bytes(
        &checkpoint_meta(&tiny[2].0),
        &tensors[..2],
    )?);
    let path = Path::new("fuzz.safetensors");
    Ok(Target {
        name: "checkpoint",
        seeds,
        dict: tokens(&[
            "\"dtype\":\"F32\"",
            "\"dtype\":\"F16\"",
            "\"shape\":[",
            "\"data_offsets\":[",
            "18446744073709551615",
            "4294967295,",
            "\"__metadata__\":{",
            "mtdp.config",
            "\":{",
            "}",
            "]",
        ]),
        max_len: 1 << 21,
        text: false,
        smoke_iters: 10_000,
        custom: Some(mutate_safetensors_header),
        run: Box::new(move |input| Checkpoint::from_bytes(input, path, &Device::Cpu).is_ok()),
    })
}

fn checkpoint_config_target() -> Result<Target, String> {
    let tiny = tiny_checkpoints()?;
    let mut seeds: Vec<Vec<u8>> = tiny.iter().map(|(j, _)| j.clone().into_bytes()).collect();
    for model in [
        "dp_dit",
        "mudp",
        "mtdp:m_cross_attention",
        "mtdp:dit_self_attention",
    ] {
        match mtdp::presets::policy_config("tiny", model) {
            Ok(cfg) => seeds.push(serde_json::to_vec(&cfg).map_err(|e| e.to_string())?),
            Err(e) => return Err(format!("preset tiny / {model}: {e}")),
        }
    }
    let cfg0 = mtdp::presets::policy_config("tiny", "mtdp").map_err(|e| e.to_string())?;
    let norm: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = tiny_normalizer(&cfg0)
        .to_tensors("normalizer.")
        .into_iter()
        .map(|(n, t)| {
            let v: Vec<f32> = t
                .flatten_all()
                .and_then(|t| t.to_vec1())
                .unwrap_or_default();
            let bytes: Vec<u8> = v.iter().flat_map(|f| f.to_le_bytes()).collect();
            (n, safetensors::Dtype::F32, t.dims().to_vec(), bytes)
        })
        .collect();
    let path = Path::new("fuzz.safetensors");
    Ok(Target {
        name: "checkpoint_config",
        seeds,
        dict: tokens(&[
            "\"horizon\":",
            "\"n_obs_steps\":",
            "\"n_action_steps\":",
            "\"action_start\":",
            "\"action_dim\":",
            "\"n_emb\":",
            "\"n_head\":",
            "\"n_layer\":",
            "\"down_dims\":[",
            "\"cameras\":[{\"name\":\"image\",\"height\":96,\"width\":96,\"crop\":[84,84]}]",
            "\"vision\":{\"width\":8}",
            "\"low_dim\":[{\"name\":\"obs\",\"dim\":20}]",
            "\"num_train_timesteps\":",
            "18446744073709551615",
            "4294967295",
            "null",
            "{",
            "}",
            "[",
            "]",
            ",",
        ]),
        max_len: 1 << 14,
        text: true,
        smoke_iters: 10_000,
        custom: None,
        run: Box::new(move |input| {
            let Ok(json) = std::str::from_utf8(input) else {
                return false;
            };
            let Ok(file) = safetensors_bytes(&checkpoint_meta(json), &norm) else {
                return false;
            };
            match Checkpoint::from_bytes(&file, path, &Device::Cpu) {
                Ok(ck) => {
                    // the file holds no network weights: the build reports them missing,
                    // after building every module the config describes
                    let _ = Policy::from_checkpoint(ck, path);
                    true
                }
                Err(_) => false,
            }
        }),
    })
}

// ------------------------------------------------------------------------------------------
// diffusion_policy .ckpt files (zip + pickle).

const CKPT_FIXTURES: &[&str] = &[
    "dp_transformer_lowdim_pusht.ckpt",
    "dp_unet_lowdim_pusht.ckpt",
];

/// The entries of a zip: (name, bytes), in order.
type ZipEntries = Vec<(String, Vec<u8>)>;

fn zip_entries(bytes: &[u8]) -> Result<ZipEntries, String> {
    let mut z = zip::ZipArchive::new(Cursor::new(bytes)).map_err(|e| e.to_string())?;
    let mut out = vec![];
    for i in 0..z.len() {
        let mut f = z.by_index(i).map_err(|e| e.to_string())?;
        let mut data = vec![];
        f.read_to_end(&mut data).map_err(|e| e.to_string())?;
        let name = f.name().map_err(|e| e.to_string())?.into_owned();
        out.push((name, data));
    }
    Ok(out)
}

fn write_zip(entries: &[(String, Vec<u8>)]) -> Result<Vec<u8>, String> {
    let mut z = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let o =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (n, d) in entries {
        z.start_file(n.as_str(), o).map_err(|e| e.to_string())?;
        z.write_all(d).map_err(|e| e.to_string())?;
    }
    z.finish()
        .map(|c| c.into_inner())
        .map_err(|e| e.to_string())
}

fn pickle_dict() -> Vec<Vec<u8>> {
    let mut d: Vec<Vec<u8>> = vec![
        b"(".to_vec(),
        b")".to_vec(),
        b"]".to_vec(),
        b"}".to_vec(),
        b"t".to_vec(),
        b"l".to_vec(),
        b"d".to_vec(),
        b"u".to_vec(),
        b"e".to_vec(),
        b"R".to_vec(),
        b"b".to_vec(),
        b"Q".to_vec(),
        b"h\x00".to_vec(),
        b"q\x01".to_vec(),
        b"\x94".to_vec(),
        b"\x85".to_vec(),
        b"\x86".to_vec(),
        b"\x87".to_vec(),
        b"\x2e".to_vec(),
        b"K\xff".to_vec(),
        b"J\xff\xff\xff\x7f".to_vec(),
        b"M\xff\xff".to_vec(),
        b"\x8a\x08\xff\xff\xff\xff\xff\xff\xff\x7f".to_vec(),
        b"X\xff\xff\xff\xff".to_vec(),
        b"\x8d\xff\xff\xff\xff\xff\xff\xff\xff".to_vec(),
        b"ctorch._utils\n_rebuild_tensor_v2\n".to_vec(),
        b"ccollections\nOrderedDict\n".to_vec(),
        b"cbuiltins\nset\n".to_vec(),
        b"c_codecs\nencode\n".to_vec(),
        b"X\x07\x00\x00\x00storage".to_vec(),
        b"ctorch\nFloatStorage\n".to_vec(),
        b"ctorch\nHalfStorage\n".to_vec(),
        b"X\x02\x00\x00\x00${".to_vec(),
    ];
    d.extend(tokens(&[
        "_content",
        "_target_",
        "${policy.horizon}",
        "${..n_obs_steps}",
    ]));
    d
}

/// Re-encodes one pickle integer (`K x`, `M xx` or `J xxxx`; any such byte after a random
/// point is taken for one) as an extreme value in another encoding (`LONG1` for 64 bits), so
/// that sizes, strides and cfg values reach the importer's arithmetic.
fn mutate_pickle_int(d: &mut Vec<u8>, rng: &mut StdRng) {
    if d.is_empty() {
        return;
    }
    let start = rng.gen_range(0..d.len());
    let Some(i) = (start..d.len())
        .chain(0..start)
        .find(|&i| matches!(d[i], b'K' | b'M' | b'J'))
    else {
        return;
    };
    let old_len = match d[i] {
        b'K' => 2,
        b'M' => 3,
        _ => 5,
    };
    if i + old_len > d.len() {
        return;
    }
    const VALUES: &[i64] = &[
        i64::MAX,
        i64::MIN,
        -1,
        0,
        1,
        2,
        3,
        255,
        65_536,
        1 << 24,
        (1 << 24) + 1,
        1 << 31,
        u32::MAX as i64,
        1 << 32,
        1 << 40,
        1 << 62,
    ];
    let v = VALUES[rng.gen_range(0..VALUES.len())];
    let enc: Vec<u8> = if (0..256).contains(&v) {
        vec![b'K', v as u8]
    } else if (0..65_536).contains(&v) {
        let mut e = vec![b'M'];
        e.extend_from_slice(&(v as u16).to_le_bytes());
        e
    } else if let Ok(w) = i32::try_from(v) {
        let mut e = vec![b'J'];
        e.extend_from_slice(&w.to_le_bytes());
        e
    } else {
        let mut e = vec![0x8a, 8];
        e.extend_from_slice(&v.to_le_bytes());
        e
    };
    d.splice(i..i + old_len, enc);
}

fn ckpt_zip_target() -> Result<Target, String> {
    let seeds = vec![read(&fixture(CKPT_FIXTURES[0]))?];
    let path = Path::new("fuzz.ckpt");
    Ok(Target {
        name: "ckpt_zip",
        seeds,
        dict: vec![
            b"PK\x01\x02".to_vec(),
            b"PK\x03\x04".to_vec(),
            b"PK\x05\x06".to_vec(),
            b"PK\x06\x06".to_vec(),
            b"PK\x06\x07".to_vec(),
            b"data.pkl".to_vec(),
            b"byteorder".to_vec(),
        ],
        max_len: 1 << 22,
        text: false,
        smoke_iters: 10_000,
        custom: None,
        run: Box::new(move |input| import_dp_bytes(input.to_vec(), path).is_ok()),
    })
}

/// The state_dict tensors of each fixture (for the mapping's shape checks).
fn fixture_tensors() -> Result<Vec<BTreeMap<String, Tensor>>, String> {
    CKPT_FIXTURES
        .iter()
        .map(|f| {
            import_dp_checkpoint(&fixture(f))
                .map(|(_, t, _)| t)
                .map_err(|e| e.to_string())
        })
        .collect()
}

/// The entries of a fixture's zip and the index of its `data.pkl`.
fn fixture_pickle(name: &str) -> Result<(ZipEntries, usize), String> {
    let entries = zip_entries(&read(&fixture(name))?)?;
    let k = entries
        .iter()
        .position(|(n, _)| n.ends_with("/data.pkl"))
        .ok_or_else(|| format!("{name} has no data.pkl"))?;
    Ok((entries, k))
}

fn ckpt_pickle_target() -> Result<Target, String> {
    let mut seeds = vec![];
    for f in CKPT_FIXTURES {
        let (entries, k) = fixture_pickle(f)?;
        seeds.push(entries[k].1.clone());
    }
    let tensors = fixture_tensors()?;
    Ok(Target {
        name: "ckpt_pickle",
        seeds,
        dict: pickle_dict(),
        max_len: 1 << 20,
        text: false,
        smoke_iters: 10_000,
        custom: Some(mutate_pickle_int),
        run: Box::new(move |input| {
            let Ok(pk) = Pickle::parse(input) else {
                return false;
            };
            let Some(cfg) = pk.get(&pk.root, "cfg") else {
                return false;
            };
            let Ok(cfg) = omegaconf::to_json(&pk, cfg) else {
                return false;
            };
            let mut ok = false;
            for t in &tensors {
                ok |= mapping::policy_config(&cfg, t).is_ok();
            }
            ok
        }),
    })
}

fn ckpt_pickle_zip_target() -> Result<Target, String> {
    let (entries, k) = fixture_pickle(CKPT_FIXTURES[0])?;
    let seeds = vec![entries[k].1.clone()];
    let path = Path::new("fuzz.ckpt");
    Ok(Target {
        name: "ckpt_pickle_zip",
        seeds,
        dict: pickle_dict(),
        max_len: 1 << 20,
        text: false,
        smoke_iters: 10_000,
        custom: Some(mutate_pickle_int),
        run: Box::new(move |input| {
            let mut e = entries.clone();
            e[k].1 = input.to_vec();
            match write_zip(&e) {
                Ok(z) => import_dp_bytes(z, path).is_ok(),
                Err(_) => false,
            }
        }),
    })
}

// ------------------------------------------------------------------------------------------
// Command line and parameter files.

const ARG_SEEDS: &[&[&str]] = &[
    &[
        "--ros-args",
        "--params-file",
        "config/pusht_lowdim_mtdp.yaml",
    ],
    &[
        "extra",
        "--ros-args",
        "-p",
        "seed:=3",
        "-p",
        "image_topics:=[/a/image_raw, /b/image_raw]",
        "-r",
        "__ns:=/robot1",
        "-r",
        "__node:=pol",
        "-r",
        "/joint_states:=/js",
        "-r",
        "pol:~/action_chunk:=/cmd",
        "--log-level",
        "info",
        "--",
        "tail",
    ],
    &[
        "--ros-args",
        "--param",
        "control_rate_hz:=10.0",
        "-p",
        "use_sim_time:=true",
        "--remap",
        "__name:=x",
        "--enable-rosout-logs",
        "-e",
        "/enclave",
        "--ros-args",
        "-p",
        "action_joint_names:=[action_x, action_y]",
    ],
];

fn ros_args_target() -> Target {
    let seeds = ARG_SEEDS
        .iter()
        .map(|a| a.join("\0").into_bytes())
        .collect();
    Target {
        name: "ros_args",
        seeds,
        dict: tokens(&[
            "\0--ros-args\0",
            "\0--params-file\0",
            "\0-p\0",
            "\0--param\0",
            "\0-r\0",
            "\0--remap\0",
            "\0--\0",
            "\0--log-level\0",
            "\0-e\0",
            ":=",
            "__ns",
            "__node",
            "~/",
            "/",
            ":",
            "[",
            "]",
            "{",
            "}",
            "!!binary ",
            "&a ",
            "*a",
        ]),
        max_len: 1 << 12,
        text: true,
        smoke_iters: 10_000,
        custom: None,
        run: Box::new(|input| {
            let args: Vec<String> = input
                .split(|&b| b == 0)
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect();
            let Ok(ros) = parse_args(args) else {
                return false;
            };
            let (name, ns) = ros.node_identity("mtdp_node");
            let fqn = format!("{}/{name}", ns.trim_end_matches('/'));
            for topic in ["~/action_chunk", "/joint_states", "image", "~"] {
                let resolved = resolve_name(topic, &ns, &name);
                let _ = ros.remap(&resolved, &ns, &name);
            }
            // parameter files named by fuzzed arguments are not opened
            if ros
                .sources
                .iter()
                .all(|s| matches!(s, ParamSource::Override(..)))
            {
                if let Ok(raw) = ros.parameters(&fqn) {
                    let _ = NodeParams::from_raw(&raw);
                }
            }
            true
        }),
    }
}

fn params_file_target() -> Result<Target, String> {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config");
    let mut seeds = vec![];
    for f in [
        "pusht_lowdim_mtdp.yaml",
        "pusht_image_mtdp.yaml",
        "robosuite_lift_mtdp.yaml",
        "pusht_lowdim_mtdp_dpmpp.yaml",
    ] {
        seeds.push(read(&config.join(f))?);
    }
    seeds.push(
        b"/**:\n  ros__parameters:\n    a: 1\n    b: {c: 2.5}\n/r1:\n  mtdp_node:\n    ros__parameters:\n      a: 7\n      names: [x, y]\nother:\n  ros__parameters:\n    a: 9\n/*/mtdp_node:\n  ros__parameters:\n    seed: 4\n"
            .to_vec(),
    );
    let path = Path::new("fuzz.yaml");
    Ok(Target {
        name: "params_file",
        seeds,
        dict: tokens(&[
            "/**",
            "/*",
            "**/",
            "ros__parameters:",
            "mtdp_node:",
            "/robot1:",
            ":\n  ",
            "\n    ",
            ": ",
            "- ",
            "[",
            "]",
            "{",
            "}",
            "&a ",
            "*a",
            "!!str ",
            "!!binary ",
            "? ",
            "'",
            "\"",
            "~",
            "null",
            "<<: *a\n",
        ]),
        max_len: 1 << 14,
        text: true,
        smoke_iters: 10_000,
        custom: None,
        run: Box::new(move |input| {
            let Ok(text) = std::str::from_utf8(input) else {
                return false; // read_to_string refuses it
            };
            let mut ok = false;
            for fqn in ["/mtdp_node", "/robot1/mtdp_node"] {
                if let Ok(raw) = parse_params_yaml(text, path, fqn) {
                    ok = true;
                    let _ = NodeParams::from_raw(&raw);
                }
            }
            ok
        }),
    })
}
