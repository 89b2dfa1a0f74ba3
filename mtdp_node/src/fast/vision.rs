//! The image encoder of an inference policy on the engine's kernels ([`crate::engine::resnet`]):
//! the trunks and heads of a GroupNorm image policy, copied by name from its checkpoint
//! tensors into one flat buffer, the observation steps of a request split across threads.
//!
//! BatchNorm trunks (imported policies) keep the candle path.

use std::collections::BTreeMap;
use std::sync::Mutex;

use candle_core::{DType, Tensor};

use crate::config::ObsSpec;
use crate::engine::gemm::{Isa, Precision};
use crate::engine::params::Layout;
use crate::engine::resnet::{CameraBatch, VisionNet, VisionTape};
use crate::vision::VisionNorm;
use crate::{Error, Result};

/// The engine copy of a policy's image encoder.
#[derive(Debug)]
pub struct FastVision {
    net: VisionNet,
    params: Vec<f32>,
    isa: Isa,
    threads: usize,
    /// One tape per thread, kept across requests (its buffers and the packed weights).
    tapes: Mutex<Vec<VisionTape>>,
}

impl FastVision {
    /// The encoder of `obs` from `tensors` (names `obs_encoder.*`, as in the checkpoint);
    /// `None` without cameras or with BatchNorm trunks.
    pub fn new(
        obs: &ObsSpec,
        tensors: &BTreeMap<String, Tensor>,
        threads: usize,
    ) -> Result<Option<Self>> {
        match &obs.vision {
            Some(v) if !obs.cameras.is_empty() && v.norm == VisionNorm::GroupNorm => {}
            _ => return Ok(None),
        }
        let shapes: Vec<(String, Vec<usize>)> = tensors
            .iter()
            .filter(|(k, _)| k.starts_with("obs_encoder."))
            .map(|(k, t)| (k.clone(), t.dims().to_vec()))
            .collect();
        let layout = Layout::new(shapes.iter().map(|(k, s)| (k.as_str(), s.as_slice())));
        let Some(mut net) = VisionNet::new(obs, &layout)? else {
            return Ok(None);
        };
        net.freeze();
        let mut params = vec![0f32; layout.len()];
        for s in layout.slots() {
            let v = tensors[&s.name]
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?;
            params[s.range.clone()].copy_from_slice(&v);
        }
        Ok(Some(Self {
            net,
            params,
            isa: Isa::best(Precision::F32).unwrap_or(Isa::Portable),
            threads: threads.max(1),
            tapes: Mutex::new(vec![]),
        }))
    }

    /// The GEMM path it runs.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// The condition rows (n, feature_dim) of `n` observation steps: `images[i]` is camera
    /// i's preprocessed batch (n, 3, h, w), `low` the normalized low-dim rows (n, low_dim).
    pub fn encode(&self, images: &[Tensor], low: Option<&Tensor>, n: usize) -> Result<Vec<f32>> {
        let pixels: Vec<(Vec<f32>, usize, usize)> = images
            .iter()
            .map(|x| {
                let (_, _, h, w) = x.dims4()?;
                let v = x
                    .permute((0, 2, 3, 1))?
                    .to_dtype(DType::F32)?
                    .flatten_all()?
                    .to_vec1::<f32>()?;
                Ok((v, h, w))
            })
            .collect::<Result<_>>()?;
        let low: Vec<f32> = match low {
            Some(l) => l.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?,
            None => vec![],
        };
        let f = self.net.feature_dim();
        let low_dim = low.len() / n.max(1);
        // contiguous groups of observation steps, one per thread
        let parts = self.threads.min(n).max(1);
        let bounds: Vec<(usize, usize)> = (0..parts)
            .map(|k| (k * n / parts, (k + 1) * n / parts))
            .collect();
        let mut tapes = self
            .tapes
            .lock()
            .map_err(|_| Error::input("the image encoder's buffers were poisoned by a panic"))?;
        let len = parts.max(tapes.len());
        tapes.resize_with(len, VisionTape::default);
        let run = |(a, b): (usize, usize), tape: &mut VisionTape| -> Result<Vec<f32>> {
            let cams: Vec<CameraBatch> = pixels
                .iter()
                .map(|(px, h, w)| CameraBatch {
                    pixels: &px[a * h * w * 3..b * h * w * 3],
                    h: *h,
                    w: *w,
                })
                .collect();
            let mut cond = vec![];
            self.net.forward(
                self.isa,
                &self.params,
                &cams,
                &low[a * low_dim..b * low_dim],
                b - a,
                &mut cond,
                tape,
            )?;
            Ok(cond)
        };
        let run = &run;
        let (first, rest) = tapes.split_at_mut(1);
        let outs: Vec<Result<Vec<f32>>> = if parts == 1 {
            vec![run(bounds[0], &mut first[0])]
        } else {
            std::thread::scope(|s| {
                let handles: Vec<_> = bounds[1..]
                    .iter()
                    .zip(rest.iter_mut())
                    .map(|(&r, t)| s.spawn(move || run(r, t)))
                    .collect();
                let mut outs = vec![run(bounds[0], &mut first[0])];
                outs.extend(handles.into_iter().map(|h| {
                    h.join()
                        .unwrap_or_else(|_| Err(Error::input("an image encoder thread panicked")))
                }));
                outs
            })
        };
        let mut cond = Vec::with_capacity(n * f);
        for o in outs {
            cond.extend(o?);
        }
        Ok(cond)
    }
}
