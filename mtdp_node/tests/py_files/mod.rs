//! Dataset files written by the committed Python scripts under `tests/py/` (zarr v2 / h5py /
//! numpy), shared by the dataset tests, and the error-text helpers those tests use.
//!
//! The interpreter is `$MTDP_PYTHON`, else `<repo>/.venv/bin/python` (made by `make setup`); the
//! tests fail, saying so, when neither has `zarr<3`, `h5py` and `numpy`.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

fn python() -> PathBuf {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let py = std::env::var_os("MTDP_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo.join(".venv/bin/python"));
    let ok = Command::new(&py)
        .args([
            "-c",
            "import zarr, h5py, numpy, numcodecs; assert int(zarr.__version__.split('.')[0]) < 3",
        ])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    assert!(
        ok,
        "no Python with zarr<3, h5py and numpy at {} : run `make setup` (creates .venv) or set \
         MTDP_PYTHON to such an interpreter",
        py.display()
    );
    py
}

/// Runs `tests/py/<script>` into `CARGO_TARGET_TMPDIR/<dir>` and returns that folder.
pub fn write_files(script: &str, dir: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(dir);
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/py")
        .join(script);
    let out = Command::new(python())
        .arg(&path)
        .arg(&dir)
        .output()
        .unwrap_or_else(|e| panic!("run {script}: {e}"));
    assert!(
        out.status.success(),
        "{script} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    dir
}

pub fn err_text<T>(r: mtdp::Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

pub fn assert_names(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "error `{msg}` should mention `{p}`");
    }
}
