//! Parity of `Affine::fit` with diffusion_policy's `LinearNormalizer.fit` (`limits` and
//! `gaussian`), against `tests/fixtures/normalizer.safetensors`, and the normalize /
//! unnormalize round trip.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use mtdp::normalizer::{Affine, LinearNormalizer, NormMode};

fn fixture() -> HashMap<String, Tensor> {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/normalizer.safetensors");
    candle_core::safetensors::load(&path, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn get<'a>(f: &'a HashMap<String, Tensor>, key: &str) -> &'a Tensor {
    f.get(key)
        .unwrap_or_else(|| panic!("fixture has no `{key}`"))
}

fn to_vec(t: &Tensor) -> Vec<f64> {
    t.flatten_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// Largest |a - b| / max(1, |b|): absolute near zero, relative for large values.
fn max_rel_err(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims());
    to_vec(a)
        .iter()
        .zip(to_vec(b))
        .map(|(x, y)| (x - y).abs() / y.abs().max(1.0))
        .fold(0.0, f64::max)
}

#[test]
fn fit_matches_diffusion_policy() {
    let f = fixture();
    for (mode, mname) in [
        (NormMode::Limits, "limits"),
        (NormMode::Gaussian, "gaussian"),
    ] {
        for key in ["obs", "action"] {
            let data = get(&f, &format!("data.{key}"));
            let a = Affine::fit(data, mode).unwrap();
            for (ours, part) in [(&a.scale, "scale"), (&a.offset, "offset")] {
                let want = get(&f, &format!("{mname}.{key}.{part}"));
                let err = max_rel_err(ours, want);
                eprintln!("{mname}.{key}.{part}: max rel error {err:e}");
                assert!(err < 1e-6, "{mname}.{key}.{part}: max rel error {err:e}");
            }
            let want = get(&f, &format!("{mname}.{key}.normalized"));
            let rows = data.narrow(0, 0, want.dim(0).unwrap()).unwrap();
            let got = a.normalize(&rows).unwrap();
            let err = max_rel_err(&got, want);
            eprintln!("{mname}.{key}.normalized: max rel error {err:e}");
            assert!(
                err < 1e-5,
                "{mname}.{key}.normalized: max rel error {err:e}"
            );
        }
    }
}

#[test]
fn constant_column_takes_the_range_eps_branch() {
    let f = fixture();
    let obs = get(&f, "data.obs");
    let d = obs.dim(1).unwrap();
    let last = to_vec(&obs.narrow(1, d - 1, 1).unwrap());
    assert!(
        last.iter().all(|&v| v == last[0]),
        "fixture's last obs column is constant"
    );
    let limits = Affine::fit(obs, NormMode::Limits).unwrap();
    assert_eq!(to_vec(&limits.scale)[d - 1], 1.0);
    // centred: the constant value maps to the middle of [-1, 1]
    let normalized = to_vec(&limits.normalize(obs).unwrap().narrow(1, d - 1, 1).unwrap());
    assert!(normalized.iter().all(|v| v.abs() < 1e-6), "{normalized:?}");
    let gaussian = Affine::fit(obs, NormMode::Gaussian).unwrap();
    assert_eq!(to_vec(&gaussian.scale)[d - 1], 1.0);
    // the other columns span [-1, 1] exactly under `limits`
    let n = limits.normalize(obs).unwrap();
    let mins = to_vec(&n.min(0).unwrap());
    let maxs = to_vec(&n.max(0).unwrap());
    for j in 0..d - 1 {
        assert!(
            (mins[j] + 1.0).abs() < 1e-5 && (maxs[j] - 1.0).abs() < 1e-5,
            "column {j}"
        );
    }
}

#[test]
fn normalize_unnormalize_round_trip() {
    let f = fixture();
    for key in ["obs", "action"] {
        let data = get(&f, &format!("data.{key}"));
        for mode in [NormMode::Limits, NormMode::Gaussian] {
            let a = Affine::fit(data, mode).unwrap();
            // over a batch-first (B, T, D) tensor, as the policy uses it
            let x = data.narrow(0, 0, 24).unwrap().reshape((4, 6, ())).unwrap();
            let back = a.unnormalize(&a.normalize(&x).unwrap()).unwrap();
            let err = max_rel_err(&back, &x);
            assert!(err < 1e-5, "{key} {mode:?}: round trip error {err:e}");
            assert!(
                max_rel_err(&a.normalize(&x).unwrap(), &x) > 1e-2,
                "not the identity"
            );
        }
    }
    // a normalizer survives the state_dict naming
    let mut norm = LinearNormalizer::default();
    norm.insert(
        "action",
        Affine::fit(get(&f, "data.action"), NormMode::Limits).unwrap(),
    );
    let tensors: Vec<(String, Tensor)> = norm.to_tensors("normalizer.");
    let back =
        LinearNormalizer::from_tensors("normalizer.", tensors.iter().map(|(k, v)| (k, v))).unwrap();
    let (a, b) = (norm.get("action").unwrap(), back.get("action").unwrap());
    assert_eq!(max_rel_err(&a.scale, &b.scale), 0.0);
    assert_eq!(max_rel_err(&a.offset, &b.offset), 0.0);
    assert!(back.get("obs").is_err());
}

#[test]
fn fit_rejects_empty_data() {
    let empty = Tensor::zeros((0, 3), DType::F32, &Device::Cpu).unwrap();
    assert!(Affine::fit(&empty, NormMode::Limits).is_err());
}
