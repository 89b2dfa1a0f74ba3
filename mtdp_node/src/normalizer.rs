//! diffusion_policy's `LinearNormalizer`: a per-key affine map `x * scale + offset`.
//!
//! `limits` maps each dimension's [min, max] to [-1, 1]; a dimension whose range is below
//! `range_eps` gets scale 1 and is centred (offset chosen so the midpoint of the output range is
//! hit), exactly as the reference `_fit` does. `gaussian` maps mean / std to 0 / 1.
//! Images are not fitted: they use the fixed [0, 1] -> [-1, 1] map ([`Affine::image`]).

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// How statistics become the affine map.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum NormMode {
    #[default]
    Limits,
    Gaussian,
}

/// One key's affine map over its last dimension.
#[derive(Clone, Debug)]
pub struct Affine {
    pub scale: Tensor,
    pub offset: Tensor,
}

impl Affine {
    /// Fits `data` (N, D) like `LinearNormalizer.fit(mode, output_max=1, output_min=-1, range_eps=1e-4)`.
    pub fn fit(data: &Tensor, mode: NormMode) -> Result<Self> {
        let data = data.to_dtype(DType::F64)?;
        let d = data.dim(data.rank() - 1)?;
        let flat = data.reshape(((), d))?;
        let rows = flat.to_vec2::<f64>()?;
        if rows.is_empty() {
            return Err(Error::input("cannot fit a normalizer on zero samples"));
        }
        let (out_min, out_max, eps) = (-1.0f64, 1.0f64, 1e-4f64);
        let mut scale = vec![0f64; d];
        let mut offset = vec![0f64; d];
        for j in 0..d {
            let col = rows.iter().map(|r| r[j]);
            match mode {
                NormMode::Limits => {
                    let (mn, mx) = col.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                        (a.min(v), b.max(v))
                    });
                    let range = mx - mn;
                    if range < eps {
                        // reference: input_range[ignore_dim] = output_max - output_min, then
                        // scale = 2 / range = 1, offset = out_min - scale * min, then
                        // offset[ignore_dim] = (out_max + out_min) / 2 - input_min
                        scale[j] = 1.0;
                        offset[j] = (out_max + out_min) / 2.0 - mn;
                    } else {
                        scale[j] = (out_max - out_min) / range;
                        offset[j] = out_min - scale[j] * mn;
                    }
                }
                NormMode::Gaussian => {
                    let n = rows.len() as f64;
                    let mean = col.clone().sum::<f64>() / n;
                    // torch.std is the unbiased estimator
                    let var = col.map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
                    let mut std = var.sqrt();
                    if std < eps {
                        std = 1.0;
                    }
                    scale[j] = 1.0 / std;
                    offset[j] = -mean / std;
                }
            }
        }
        let dev = data.device();
        Ok(Self {
            scale: Tensor::new(scale, dev)?.to_dtype(DType::F32)?,
            offset: Tensor::new(offset, dev)?.to_dtype(DType::F32)?,
        })
    }

    /// The identity map of size `d`.
    pub fn identity(d: usize, dev: &Device) -> Result<Self> {
        Ok(Self {
            scale: Tensor::ones(d, DType::F32, dev)?,
            offset: Tensor::zeros(d, DType::F32, dev)?,
        })
    }

    /// The fixed image map [0, 1] -> [-1, 1].
    pub fn image(dev: &Device) -> Result<Self> {
        Ok(Self {
            scale: Tensor::new(&[2f32], dev)?,
            offset: Tensor::new(&[-1f32], dev)?,
        })
    }

    pub fn dim(&self) -> usize {
        self.scale.elem_count()
    }

    pub fn normalize(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.broadcast_mul(&self.scale)?.broadcast_add(&self.offset)?)
    }

    pub fn unnormalize(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.broadcast_sub(&self.offset)?.broadcast_div(&self.scale)?)
    }
}

/// Named affine maps, one per observation key plus `action`.
#[derive(Clone, Debug, Default)]
pub struct LinearNormalizer {
    pub params: BTreeMap<String, Affine>,
}

impl LinearNormalizer {
    pub fn get(&self, key: &str) -> Result<&Affine> {
        self.params.get(key).ok_or_else(|| {
            Error::config(format!(
                "the normalizer has no statistics for `{key}` (it has: {})",
                self.params.keys().cloned().collect::<Vec<_>>().join(", ")
            ))
        })
    }

    pub fn insert(&mut self, key: impl Into<String>, a: Affine) {
        self.params.insert(key.into(), a);
    }

    /// Tensors named as diffusion_policy's state_dict: `params_dict.<key>.{scale,offset}`.
    pub fn to_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        self.params
            .iter()
            .flat_map(|(k, a)| {
                [
                    (format!("{prefix}params_dict.{k}.scale"), a.scale.clone()),
                    (format!("{prefix}params_dict.{k}.offset"), a.offset.clone()),
                ]
            })
            .collect()
    }

    /// The inverse of [`Self::to_tensors`]: picks `<prefix>params_dict.<key>.{scale,offset}`.
    pub fn from_tensors<'a>(
        prefix: &str,
        tensors: impl IntoIterator<Item = (&'a String, &'a Tensor)>,
    ) -> Result<Self> {
        let mut scale = BTreeMap::new();
        let mut offset = BTreeMap::new();
        let p = format!("{prefix}params_dict.");
        for (name, t) in tensors {
            if let Some(rest) = name.strip_prefix(&p) {
                if let Some(k) = rest.strip_suffix(".scale") {
                    scale.insert(k.to_string(), t.to_dtype(DType::F32)?);
                } else if let Some(k) = rest.strip_suffix(".offset") {
                    offset.insert(k.to_string(), t.to_dtype(DType::F32)?);
                }
            }
        }
        let mut out = LinearNormalizer::default();
        for (k, s) in scale {
            let o = offset.remove(&k).ok_or_else(|| {
                Error::config(format!("normalizer key `{k}` has a scale but no offset"))
            })?;
            out.insert(
                k,
                Affine {
                    scale: s.flatten_all()?,
                    offset: o.flatten_all()?,
                },
            );
        }
        if let Some(k) = offset.keys().next() {
            return Err(Error::config(format!(
                "normalizer key `{k}` has an offset but no scale"
            )));
        }
        Ok(out)
    }
}
