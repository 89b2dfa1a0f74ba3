//! Imports diffusion_policy workspace checkpoints (`.ckpt`, written by `torch.save` with dill)
//! without executing any pickled code, and converts them into our self-describing checkpoint.
//!
//! - [`pickle`]: a pickle reader that records calls instead of making them;
//! - [`torch_zip`]: the `torch.save` zip layout and tensor rebuilding from raw storages;
//! - [`omegaconf`]: the pickled Hydra / OmegaConf `cfg` as a plain JSON tree;
//! - [`mapping`]: that cfg (plus the weight shapes, cross-checked) to our [`PolicyConfig`].
//!
//! The payload of a workspace checkpoint is `{cfg, state_dicts: {model, ema_model, optimizer},
//! pickles}`. We take the `ema_model` state_dict (what diffusion_policy evaluates with), falling
//! back to `model` when the run had no EMA, and keep the noise network (`model.*`) and the
//! normalizer's `scale` / `offset`; recomputed buffers (`model.mask`, ...) are dropped.

pub mod mapping;
pub mod omegaconf;
pub mod pickle;
pub mod torch_zip;

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::Tensor;

use crate::checkpoint::Checkpoint;
use crate::config::PolicyConfig;
use crate::{Error, Result};

use pickle::Value;
use torch_zip::TorchArchive;

/// Buffers that the networks recompute; they are not carried over.
const DROPPED_SUFFIXES: &[&str] = &["mask", "memory_mask", "_dummy_variable"];

/// What [`import_dp_checkpoint`] returns: (config, tensors, metadata).
pub type Imported = (
    PolicyConfig,
    BTreeMap<String, Tensor>,
    BTreeMap<String, String>,
);

/// Reads a diffusion_policy workspace checkpoint.
///
/// Returns our policy config, the tensors named as our checkpoint stores them (`model.*`,
/// `normalizer.params_dict.<key>.{scale,offset}`) and metadata: `source` (file name),
/// `state_dict` (`ema_model` or `model`), `dp.policy_target`, `dp.model_target`,
/// `dp.scheduler_target`, `dp.cfg` (the whole cfg as JSON) and any notes on behaviour that
/// differs from the reference (`dp.note`).
pub fn import_dp_checkpoint(input: &Path) -> Result<Imported> {
    let bytes = std::fs::read(input).map_err(|e| Error::Io {
        path: input.into(),
        source: e,
    })?;
    import_dp_bytes(bytes, input)
}

/// [`import_dp_checkpoint`] of a file already in memory (`input` names it in errors and in the
/// `source` metadata).
pub fn import_dp_bytes(bytes: Vec<u8>, input: &Path) -> Result<Imported> {
    let ckerr = |m: String| Error::checkpoint(input, m);
    let archive = TorchArchive::read(bytes).map_err(ckerr)?;
    let pk = &archive.pickle;
    let root = &pk.root;
    if pk.dict(root).is_none() {
        return Err(ckerr(
            "the pickled payload is not a dict: not a diffusion_policy workspace checkpoint".into(),
        ));
    }
    let cfg_v = pk.get(root, "cfg").ok_or_else(|| {
        ckerr("the payload has no `cfg`: not a diffusion_policy workspace checkpoint (a bare state_dict?)".into())
    })?;
    let cfg = omegaconf::to_json(pk, cfg_v).map_err(|e| ckerr(format!("cfg: {e}")))?;
    let sds = pk
        .get(root, "state_dicts")
        .ok_or_else(|| ckerr("the payload has no `state_dicts`".into()))?;
    let (which, sd) = match pk.get(sds, "ema_model") {
        Some(sd) if pk.dict(sd).is_some_and(|d| !d.is_empty()) => ("ema_model", sd),
        _ => (
            "model",
            pk.get(sds, "model")
                .ok_or_else(|| ckerr("`state_dicts` has neither `ema_model` nor `model`".into()))?,
        ),
    };
    let items = pk
        .dict(sd)
        .ok_or_else(|| ckerr(format!("state_dicts.{which} is not a dict")))?;
    let mut tensors = BTreeMap::new();
    for (k, v) in items {
        let Value::Str(name) = k else { continue };
        let keep = (name.starts_with("model.")
            && !DROPPED_SUFFIXES
                .iter()
                .any(|s| name.rsplit('.').next() == Some(*s)))
            || (name.starts_with("normalizer.params_dict.")
                && (name.ends_with(".scale") || name.ends_with(".offset")));
        if !keep {
            continue;
        }
        if !archive.is_tensor(v) {
            return Err(ckerr(format!(
                "state_dicts.{which}[`{name}`] is not a tensor"
            )));
        }
        let t = archive
            .tensor(v)
            .map_err(|e| ckerr(format!("state_dicts.{which}[`{name}`]: {e}")))?;
        tensors.insert(name.clone(), t);
    }
    if !tensors.keys().any(|k| k.starts_with("model.")) {
        return Err(ckerr(format!(
            "state_dicts.{which} has no `model.*` weights"
        )));
    }
    let mapped = mapping::policy_config(&cfg, &tensors).map_err(|e| ckerr(e.to_string()))?;
    let mut meta = BTreeMap::new();
    let file_name = input
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_default();
    meta.insert("source".into(), file_name);
    meta.insert("state_dict".into(), which.to_string());
    meta.insert("dp.policy_target".into(), mapped.policy_target);
    meta.insert("dp.model_target".into(), mapped.model_target);
    meta.insert("dp.scheduler_target".into(), mapped.scheduler_target);
    if !mapped.notes.is_empty() {
        meta.insert("dp.note".into(), mapped.notes.join(" "));
    }
    meta.insert("dp.cfg".into(), cfg.to_string());
    Ok((mapped.config, tensors, meta))
}

/// Imports `input` (a diffusion_policy `.ckpt`) and writes it as our checkpoint at `output`.
/// Returns the metadata written (see [`import_dp_checkpoint`]).
pub fn convert(input: &Path, output: &Path) -> Result<BTreeMap<String, String>> {
    let (cfg, tensors, meta) = import_dp_checkpoint(input)?;
    Checkpoint::save(output, &cfg, &tensors, &meta)?;
    Ok(meta)
}
