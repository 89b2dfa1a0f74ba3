//! Imports diffusion_policy workspace checkpoints (`.ckpt`, written by `torch.save` with dill)
//! without executing any pickled code, and converts them into our self-describing checkpoint.
//!
//! - [`pickle`]: a pickle reader that records calls instead of making them;
//! - [`torch_zip`]: the `torch.save` zip layout and tensor rebuilding from raw storages;
//! - [`omegaconf`]: the pickled Hydra / OmegaConf `cfg` as a plain JSON tree;
//! - [`mapping`]: that cfg (plus the weight shapes, cross-checked) to our [`PolicyConfig`], for
//!   the lowdim policies, and the cfg reading shared with [`image`];
//! - [`image`]: the image policies (`DiffusionUnetHybridImagePolicy`,
//!   `DiffusionTransformerHybridImagePolicy`, `DiffusionUnetImagePolicy`): their observation
//!   encoders mapped onto ours, the condition columns reordered, the image normalization folded.
//!
//! The payload of a workspace checkpoint is `{cfg, state_dicts: {model, ema_model, optimizer},
//! pickles}`. We take the `ema_model` state_dict (what diffusion_policy evaluates with), falling
//! back to `model` when the run had no EMA, and keep the noise network (`model.*`), the
//! observation encoder of image policies (`obs_encoder.*`) and the normalizer's `scale` /
//! `offset`; recomputed buffers (`model.mask`, ...) are dropped. Which mapping applies is
//! decided by `cfg.policy._target_`.

pub mod image;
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

/// Choices the checkpoint cannot tell us.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ImportOptions {
    /// Whether the `resize_shape` resize of `DiffusionUnetImagePolicy`'s encoder antialiases:
    /// torchvision >= 0.17 does for tensors, the 0.13 that diffusion_policy pins does not.
    /// Default off (a checkpoint trained in diffusion_policy's own environment); set it for
    /// checkpoints trained with torchvision >= 0.17 (`mtdp import-dp --resize-antialias`).
    pub resize_antialias: bool,
}

/// Reads a diffusion_policy workspace checkpoint.
///
/// Returns our policy config, the tensors named as our checkpoint stores them (`model.*`,
/// `normalizer.params_dict.<key>.{scale,offset}`) and metadata: `source` (file name),
/// `state_dict` (`ema_model` or `model`), `dp.policy_target`, `dp.model_target`,
/// `dp.scheduler_target`, `dp.cfg` (the whole cfg as JSON) and any notes on behaviour that
/// differs from the reference (`dp.note`).
pub fn import_dp_checkpoint(input: &Path) -> Result<Imported> {
    import_dp_checkpoint_with(input, &ImportOptions::default())
}

/// [`import_dp_checkpoint`] with explicit [`ImportOptions`].
pub fn import_dp_checkpoint_with(input: &Path, opts: &ImportOptions) -> Result<Imported> {
    let bytes = std::fs::read(input).map_err(|e| Error::Io {
        path: input.into(),
        source: e,
    })?;
    import_dp_bytes_with(bytes, input, opts)
}

/// [`import_dp_checkpoint`] of a file already in memory (`input` names it in errors and in the
/// `source` metadata).
pub fn import_dp_bytes(bytes: Vec<u8>, input: &Path) -> Result<Imported> {
    import_dp_bytes_with(bytes, input, &ImportOptions::default())
}

/// [`import_dp_bytes`] with explicit [`ImportOptions`].
pub fn import_dp_bytes_with(
    bytes: Vec<u8>,
    input: &Path,
    opts: &ImportOptions,
) -> Result<Imported> {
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
    let header = mapping::Header::parse(&cfg).map_err(|e| ckerr(e.to_string()))?;
    let is_image = image::is_image_policy(header.class());
    let mut tensors = BTreeMap::new();
    for (k, v) in items {
        let Value::Str(name) = k else { continue };
        let last = name.rsplit('.').next();
        let keep = (name.starts_with("model.")
            && !DROPPED_SUFFIXES.iter().any(|s| last == Some(*s)))
            || (name.starts_with("normalizer.params_dict.")
                && (name.ends_with(".scale") || name.ends_with(".offset")))
            || (is_image && image::keeps_encoder_tensor(name));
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
    let (mapped, tensors) = if is_image {
        image::map(&header, tensors, opts).map_err(|e| ckerr(e.to_string()))?
    } else {
        let m = mapping::policy_config(&cfg, &tensors).map_err(|e| ckerr(e.to_string()))?;
        (m, tensors)
    };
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
    convert_with(input, output, &ImportOptions::default())
}

/// [`convert`] with explicit [`ImportOptions`].
pub fn convert_with(
    input: &Path,
    output: &Path,
    opts: &ImportOptions,
) -> Result<BTreeMap<String, String>> {
    let (cfg, tensors, meta) = import_dp_checkpoint_with(input, opts)?;
    Checkpoint::save(output, &cfg, &tensors, &meta)?;
    Ok(meta)
}
