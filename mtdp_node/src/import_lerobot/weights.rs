//! LeRobot's `model.safetensors` names mapped to ours, and the condition columns reordered.
//!
//! | LeRobot (`diffusion.` prefix) | ours |
//! |---|---|
//! | `rgb_encoder.backbone.{0,1,4..7}.*` (`rgb_encoder.<i>.` per camera) | `obs_encoder.obs_nets.{rgb,<camera>}.{conv1,bn1,layer1..4}.*` |
//! | `rgb_encoder.pool.nets.*`, `rgb_encoder.out.*` | `obs_encoder.obs_nets.*.pool.nets.*`, `.out.*` |
//! | `rgb_encoder.pool.pos_grid` | (rebuilt; its size is checked) |
//! | `unet.<block>.conv1.block.*` / `conv2.block.*` | `model.<block>.blocks.0.block.*` / `blocks.1.block.*` |
//! | `unet.{down,up}_modules.<i>.2.{weight,bias}` (bare convs) | `model.{down,up}_modules.<i>.2.conv.*` |
//! | `unet.*` otherwise | `model.*` (diffusion_policy's `ConditionalUnet1D` names) |
//!
//! `._orig_mod` infixes (left by `torch.compile`) are removed first; `num_batches_tracked` and
//! the pre-0.4 statistics buffers are not weights and are dropped.
//!
//! LeRobot's per-step condition is [state, camera features (input order), env state]; our
//! encoder emits [camera features, state, env state]. The UNet reads the condition only through
//! each residual block's FiLM `cond_encoder.1` Linear, so permuting that Linear's input columns
//! ([`permute_condition_columns`]) makes the two networks compute the same function exactly.

use std::collections::BTreeMap;

use candle_core::{DType, Tensor};

use crate::{Error, Result};

/// Renames one LeRobot tensor. `Ok(None)`: not a weight of ours (dropped).
/// `cameras` are our camera names in input order (per-camera encoders are `rgb_encoder.<i>`).
pub fn rename(key: &str, cameras: &[String], separate: bool) -> Result<Option<String>> {
    let key = key.replace("._orig_mod", "");
    if key.starts_with("normalize_inputs.")
        || key.starts_with("normalize_targets.")
        || key.starts_with("unnormalize_outputs.")
        || key.ends_with(".num_batches_tracked")
    {
        return Ok(None);
    }
    let unknown = || {
        Error::config(format!(
            "model.safetensors: tensor `{key}` is not part of LeRobot's diffusion policy as this \
             importer knows it"
        ))
    };
    let Some(rest) = key.strip_prefix("diffusion.") else {
        return Err(unknown());
    };
    if let Some(unet) = rest.strip_prefix("unet.") {
        let mut name = unet
            .replace(".conv1.block.", ".blocks.0.block.")
            .replace(".conv2.block.", ".blocks.1.block.");
        for stage in ["down_modules.", "up_modules."] {
            if let Some(tail) = name.strip_prefix(stage) {
                let parts: Vec<&str> = tail.split('.').collect();
                if let [i, "2", p @ ("weight" | "bias")] = parts.as_slice() {
                    name = format!("{stage}{i}.2.conv.{p}");
                }
            }
        }
        return Ok(Some(format!("model.{name}")));
    }
    let Some(enc) = rest.strip_prefix("rgb_encoder.") else {
        return Err(unknown());
    };
    let (camera, inner) = if separate {
        let (idx, inner) = enc.split_once('.').ok_or_else(unknown)?;
        let i: usize = idx.parse().map_err(|_| unknown())?;
        let cam = cameras.get(i).ok_or_else(|| {
            Error::config(format!(
                "model.safetensors: `{key}` is the encoder of camera {i}, but the config has {} \
                 cameras",
                cameras.len()
            ))
        })?;
        (cam.as_str(), inner)
    } else {
        ("rgb", enc)
    };
    if inner == "pool.pos_grid" {
        return Ok(None);
    }
    let ours = if let Some(b) = inner.strip_prefix("backbone.") {
        let (idx, tail) = b.split_once('.').ok_or_else(unknown)?;
        crate::vision::resnet::sequential_child_name(idx)
            .map(|child| format!("{child}.{tail}"))
            .ok_or_else(unknown)?
    } else if inner.starts_with("pool.nets.") || inner.starts_with("out.") {
        inner.to_string()
    } else {
        return Err(unknown());
    };
    Ok(Some(format!("obs_encoder.obs_nets.{camera}.{ours}")))
}

/// The `pos_grid` buffers (LeRobot's SpatialSoftmax grid, (h*w, 2)) by our camera-net name.
pub fn pos_grids<'t>(
    tensors: &'t BTreeMap<String, Tensor>,
    cameras: &[String],
    separate: bool,
) -> Vec<(String, &'t Tensor)> {
    tensors
        .iter()
        .filter_map(|(k, t)| {
            let k = k.replace("._orig_mod", "");
            let enc = k.strip_prefix("diffusion.rgb_encoder.")?;
            let inner = enc.strip_suffix("pool.pos_grid")?;
            let net = if separate {
                let i: usize = inner.strip_suffix('.')?.parse().ok()?;
                cameras.get(i)?.clone()
            } else if inner.is_empty() {
                "rgb".to_string()
            } else {
                return None;
            };
            Some((net, t))
        })
        .collect()
}

/// Reorders the condition columns of a FiLM Linear weight (out, lead + steps * d): within each
/// of the `steps` blocks of `d` columns after the first `lead`, our column `p` takes source
/// column `order[p]`. `order` must be a permutation of `0..d`.
pub fn permute_condition_columns(
    weight: &Tensor,
    lead: usize,
    steps: usize,
    order: &[usize],
) -> Result<Tensor> {
    let d = order.len();
    let cols = weight.dim(1)?;
    if cols != lead + steps * d {
        return Err(Error::config(format!(
            "a condition Linear has {cols} input columns, expected {lead} + {steps} x {d}"
        )));
    }
    let mut seen = vec![false; d];
    for &o in order {
        if o >= d || std::mem::replace(&mut seen[o], true) {
            return Err(Error::config("condition column order is not a permutation"));
        }
    }
    let mut idx: Vec<u32> = (0..lead as u32).collect();
    for s in 0..steps {
        idx.extend(order.iter().map(|&o| (lead + s * d + o) as u32));
    }
    let idx = Tensor::new(idx, weight.device())?;
    Ok(weight.to_dtype(DType::F32)?.index_select(&idx, 1)?)
}
