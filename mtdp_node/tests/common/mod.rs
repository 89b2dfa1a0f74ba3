//! Helpers shared by the integration tests: fixture loading and tensor comparison.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{Device, Tensor};

pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// Tensors and metadata of a fixture safetensors file.
pub fn load_fixture(name: &str) -> (HashMap<String, Tensor>, HashMap<String, String>) {
    let path = fixture(name);
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).expect("safetensors header");
    let md = meta.metadata().clone().unwrap_or_default();
    let ts = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).expect("tensors");
    (ts, md.into_iter().collect())
}

/// Max |a - b| and max |b|.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> (f32, f32) {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let d = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    let m = b.iter().map(|x| x.abs()).fold(0f32, f32::max);
    (d, m)
}

/// Max |a - b| of two tensors of one shape.
pub fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
    max_abs_diff(a, b).0
}

/// Max |a - b| of two slices (compared up to the shorter one's length).
pub fn max_abs_slice(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
}

/// Asserts `got` matches `want` within `rel * max(1, max|want|)`.
pub fn assert_close(got: &Tensor, want: &Tensor, rel: f32, what: &str) {
    let (d, m) = max_abs_diff(got, want);
    let tol = rel * m.max(1.0);
    assert!(d <= tol, "{what}: max abs error {d:e} > tolerance {tol:e}");
    eprintln!("{what}: max abs error {d:e} (tolerance {tol:e})");
}

/// Sub-map of the tensors under `prefix.`, prefix kept.
pub fn with_prefix(ts: &HashMap<String, Tensor>, prefix: &str) -> HashMap<String, Tensor> {
    ts.iter()
        .filter(|(k, _)| k.starts_with(prefix))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect()
}

/// A copy of fixture folder `name` in a fresh temporary folder, with every `*.zst` file
/// decompressed (the large weight files of the importer fixtures are committed compressed; the
/// decompressed bytes are exactly what the reference library wrote).
pub fn unpacked_fixture_dir(name: &str) -> PathBuf {
    let src = fixture(name);
    let dst = std::env::temp_dir().join(format!(
        "mtdp_fixture_{}_{}_{}",
        name.replace('/', "_"),
        std::process::id(),
        NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dst);
    std::fs::create_dir_all(&dst).unwrap();
    for entry in std::fs::read_dir(&src).unwrap_or_else(|e| panic!("{}: {e}", src.display())) {
        let path = entry.unwrap().path();
        let file = path.file_name().unwrap().to_string_lossy().into_owned();
        match file.strip_suffix(".zst") {
            Some(plain) => {
                let input = std::fs::File::open(&path).unwrap();
                let bytes = zstd::stream::decode_all(input)
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                std::fs::write(dst.join(plain), bytes).unwrap();
            }
            None => {
                std::fs::copy(&path, dst.join(&file)).unwrap();
            }
        }
    }
    dst
}

static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Fixture file `name` (committed as `name.zst`) decompressed into a fresh temporary file.
pub fn unpacked_fixture_file(name: &str) -> PathBuf {
    let src = fixture(&format!("{name}.zst"));
    let input = std::fs::File::open(&src).unwrap_or_else(|e| panic!("{}: {e}", src.display()));
    let bytes =
        zstd::stream::decode_all(input).unwrap_or_else(|e| panic!("{}: {e}", src.display()));
    let dst = std::env::temp_dir().join(format!(
        "mtdp_fixture_{}_{}_{name}",
        std::process::id(),
        NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ));
    std::fs::write(&dst, bytes).unwrap();
    dst
}

/// Runs the `mtdp` CLI binary of this build with `args` (built only with both features).
#[cfg(all(feature = "train", feature = "import"))]
pub fn run_mtdp(args: &[&std::ffi::OsStr]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_mtdp"))
        .args(args)
        .output()
        .expect("run mtdp")
}

/// The stdout of a successful run; panics with its output otherwise.
pub fn succeeded(out: &std::process::Output, what: &str) -> String {
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{what} failed: {}{}",
        stdout,
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// Runs `mtdp <command> input -o output` expecting a refusal: exit status 1, one line on stderr
/// naming every `needle`, no panic, and no output file. Returns that line.
#[cfg(all(feature = "train", feature = "import"))]
pub fn assert_import_refused(
    command: &str,
    input: &std::path::Path,
    output: &std::path::Path,
    needles: &[&str],
) -> String {
    let out = run_mtdp(&[
        command.as_ref(),
        input.as_os_str(),
        "-o".as_ref(),
        output.as_os_str(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(
        out.status.code(),
        Some(1),
        "expected exit 1, got {:?}: {err}",
        out.status
    );
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "expected one line: {err}"
    );
    for n in needles {
        assert!(err.contains(n), "expected `{n}` in: {err}");
    }
    assert!(!err.contains("panicked"), "{err}");
    assert!(!output.exists(), "{} was written", output.display());
    err
}

/// A tensor's values as f32, flattened.
pub fn values(t: &Tensor) -> Vec<f32> {
    t.to_dtype(candle_core::DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// max |a - b| / max(1, max |b|): the per-tensor relative error the engine tests bound.
pub fn rel(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    max_abs_slice(a, b) / b.iter().map(|x| x.abs()).fold(1f32, f32::max)
}
