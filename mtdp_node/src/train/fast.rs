//! The training step on the fast engine ([`crate::engine`]): the network's forward and
//! backward on the engine's kernels, AdamW and the EMA fused over one flat buffer.
//!
//! The data side is shared with the reference engine: [`Policy::training_inputs`] draws the
//! same noise and timesteps from the same per-step streams, so both engines see identical
//! batches. An image policy's images are preprocessed there too (resize, the random crops,
//! the image map); its trunks and heads run on the engine ([`crate::engine::resnet`]), which
//! writes the condition rows and takes d(cond) back through them.

use std::collections::{BTreeMap, HashMap};
use std::ops::Range;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::dataset::sequence::SequenceDataset;
use crate::engine::gemm::{Isa, Precision};
use crate::engine::net::{NetTape, Network};
use crate::engine::ops::MaskRng;
use crate::engine::optim::{FlatAdamW, FlatEma};
use crate::engine::params::Layout;
use crate::engine::resnet::{CameraBatch, VisionNet, VisionTape};
use crate::engine::transformer::Input;
use crate::policy::Policy;
use crate::train::ema::EmaConfig;
use crate::train::optim::AdamWConfig;
use crate::{Error, Result};

/// One data-parallel worker's buffers, kept across steps.
struct Worker {
    tape: NetTape,
    grads: Vec<f32>,
    /// The image encoder's tape and the condition rows it wrote (image policies).
    vision: VisionTape,
    cond: Vec<f32>,
}

impl Worker {
    fn new(net: &Network, len: usize) -> Self {
        Self {
            tape: net.tape(),
            grads: vec![0.0; len],
            vision: VisionTape::default(),
            cond: vec![],
        }
    }
}

/// What a step of the fast engine reports.
pub struct FastStep {
    pub loss: f64,
    pub samples: usize,
    pub t_fwd: f64,
    pub t_bwd: f64,
}

/// The fast engine's training state: parameters, gradients, optimizer moments and EMA in
/// flat buffers of one [`Layout`].
pub struct FastBackend {
    net: Network,
    /// The action horizon (the UNet's sequence length).
    horizon: usize,
    n_obs_steps: usize,
    layout: Layout,
    pub isa: Isa,
    params: Vec<f32>,
    grads: Vec<f32>,
    opt: FlatAdamW,
    ema: FlatEma,
    workers: Vec<Worker>,
    /// The image encoder (image policies) and the image sizes its trunks see.
    vision: Option<VisionNet>,
    image_sizes: Vec<(usize, usize)>,
    /// The image encoder's candle variables and their ranges, kept equal to the engine's
    /// parameters after every step (the candle policy encodes validation batches).
    vision_vars: Vec<(Range<usize>, Var)>,
}

/// Whether the fast engine trains `policy`'s network: every family, except diffusion_policy's
/// encoder-only DP-Transformer (`time_as_cond: false`).
pub fn supports(cfg: &crate::config::PolicyConfig) -> bool {
    !matches!(&cfg.model, crate::model::ModelConfig::DpTransformer(c) if !c.time_as_cond)
}

/// The GEMM path of `precision` on this machine, or why there is none.
pub fn isa_for(precision: Precision) -> Result<Isa> {
    Isa::best(precision).ok_or_else(|| {
        Error::config(format!(
            "precision: {} needs AMX or AVX-512 BF16, which this CPU does not have \
             (use precision: auto to train in f32 where bf16 is missing)",
            precision.name()
        ))
    })
}

fn tensor_values(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
}

impl FastBackend {
    /// The engine over the initial values of `vars` (the same initialisation as the
    /// reference engine's).
    pub fn new(
        policy: &Policy,
        vars: &BTreeMap<String, Var>,
        isa: Isa,
        workers: usize,
        adam: AdamWConfig,
        ema: EmaConfig,
    ) -> Result<Self> {
        let shapes: Vec<(String, Vec<usize>)> = vars
            .iter()
            .map(|(k, v)| (k.clone(), v.dims().to_vec()))
            .collect();
        let layout = Layout::new(shapes.iter().map(|(k, s)| (k.as_str(), s.as_slice())));
        let net = Network::new(&policy.config().model, &layout)?;
        let obs = &policy.config().obs;
        let vision = VisionNet::new(obs, &layout)?;
        let image_sizes = obs
            .cameras
            .iter()
            .map(|c| c.crop.unwrap_or_else(|| c.pre_crop_size()))
            .collect();
        let mut params = vec![0f32; layout.len()];
        let mut vision_vars = vec![];
        for s in layout.slots() {
            let v = &vars[&s.name];
            params[s.range.clone()].copy_from_slice(&tensor_values(v.as_tensor())?);
            if s.name.starts_with("obs_encoder.") {
                vision_vars.push((s.range.clone(), v.clone()));
            }
        }
        let opt = FlatAdamW::new(&layout, adam);
        let ema = FlatEma::new(&params, ema);
        Ok(Self {
            grads: vec![0.0; layout.len()],
            workers: (0..workers.max(1))
                .map(|_| Worker::new(&net, layout.len()))
                .collect(),
            horizon: policy.config().horizon,
            n_obs_steps: policy.config().n_obs_steps,
            net,
            layout,
            isa,
            params,
            opt,
            ema,
            vision,
            image_sizes,
            vision_vars,
        })
    }

    /// Forward and backward of one batch split over the workers (`shards`); shard `k` draws
    /// its noise from `StdRng(seed_k)` and its dropout masks from `drop_seed_k`.
    pub fn compute(
        &mut self,
        policy: &Policy,
        data: &SequenceDataset,
        shards: &[&[usize]],
        seeds: &[(u64, u64)],
    ) -> Result<FastStep> {
        self.compute_with(
            |k| ShardData::from_dataset(policy, data, shards[k], seeds[k]),
            shards.len(),
        )
    }

    /// [`Self::compute`] over the shard inputs `make(k)`, k < `n_shards` (at most one per
    /// worker).
    pub fn compute_with(
        &mut self,
        make: impl Fn(usize) -> Result<ShardData> + Sync,
        n_shards: usize,
    ) -> Result<FastStep> {
        let start = Instant::now();
        let (net, params, isa, vision) = (&self.net, &self.params, self.isa, self.vision.as_ref());
        let make = &make;

        let run = move |k: usize, w: &mut Worker| {
            let _ftz = crate::engine::math::flush_denormals();
            let d = make(k)?;
            shard(net, params, isa, vision, &d, w)
        };
        let run = &run;
        // shard 0 on this thread, the others on their own
        let mut ws = self.workers.iter_mut().take(n_shards.max(1));
        let w0 = ws.next();
        let outs: Vec<Result<(f64, usize, f64)>> = std::thread::scope(|s| {
            let handles: Vec<_> = ws
                .enumerate()
                .map(|(k, w)| s.spawn(move || run(k + 1, w)))
                .collect();
            let mut outs = vec![match w0 {
                Some(w) => run(0, w),
                None => Err(Error::input("the fast engine has no worker")),
            }];
            outs.extend(handles.into_iter().map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(Error::input("a training worker thread panicked")))
            }));
            outs
        });
        let outs: Vec<(f64, usize, f64)> = outs.into_iter().collect::<Result<_>>()?;
        let total: usize = outs.iter().map(|o| o.1).sum();
        self.grads.iter_mut().for_each(|g| *g = 0.0);
        let mut loss = 0.0;
        for (w, o) in self.workers.iter().zip(&outs) {
            let wt = (o.1 as f64 / total.max(1) as f64) as f32;
            loss += o.0 * o.1 as f64 / total.max(1) as f64;
            self.grads
                .iter_mut()
                .zip(&w.grads)
                .for_each(|(g, x)| *g += wt * x);
        }
        let t_fwd = outs.iter().map(|o| o.2).fold(0.0, f64::max);
        Ok(FastStep {
            loss,
            samples: total,
            t_fwd,
            t_bwd: (start.elapsed().as_secs_f64() - t_fwd).max(0.0),
        })
    }

    /// AdamW and the EMA update; returns (gradient norm, EMA decay).
    pub fn apply(&mut self, lr: f64) -> Result<(f64, f64)> {
        // Adam's second moments of tiny gradients are denormal
        let _ftz = crate::engine::math::flush_denormals();
        let norm = self.opt.step(&mut self.params, &self.grads, lr)?;
        let decay = self.ema.update(&self.params);
        self.sync_vision()?;
        Ok((norm, decay))
    }

    /// Copies the vision encoder's parameters into its candle variables.
    fn sync_vision(&self) -> Result<()> {
        for (r, v) in &self.vision_vars {
            v.set(&Tensor::from_slice(
                &self.params[r.clone()],
                v.dims(),
                &Device::Cpu,
            )?)?;
        }
        Ok(())
    }

    fn tensors(&self, buf: &[f32], prefix: &str) -> Result<BTreeMap<String, Tensor>> {
        self.layout
            .slots()
            .iter()
            .map(|s| {
                Ok((
                    format!("{prefix}{}", s.name),
                    Tensor::from_slice(&buf[s.range.clone()], s.shape.as_slice(), &Device::Cpu)?,
                ))
            })
            .collect()
    }

    pub fn raw_weights(&self) -> Result<BTreeMap<String, Tensor>> {
        self.tensors(&self.params, "")
    }

    pub fn ema_weights(&self) -> Result<BTreeMap<String, Tensor>> {
        self.tensors(&self.ema.weights, "")
    }

    pub fn ema_updates(&self) -> u64 {
        self.ema.updates
    }

    /// The optimizer moments, named as the reference engine names them.
    pub fn opt_tensors(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut t = self.tensors(&self.opt.m, "adam.m.")?;
        t.extend(self.tensors(&self.opt.v, "adam.v.")?);
        Ok(t)
    }

    /// Restores a saved state (the reference engine's names: `raw.`, `ema.`, `adam.m.`,
    /// `adam.v.`).
    pub fn restore(
        &mut self,
        ts: &HashMap<String, Tensor>,
        step: u64,
        ema_updates: u64,
    ) -> Result<()> {
        let slots = self.layout.slots().to_vec();
        for s in &slots {
            for (prefix, buf) in [
                ("raw.", &mut self.params),
                ("ema.", &mut self.ema.weights),
                ("adam.m.", &mut self.opt.m),
                ("adam.v.", &mut self.opt.v),
            ] {
                let key = format!("{prefix}{}", s.name);
                let t = ts.get(&key).ok_or_else(|| {
                    Error::config(format!(
                        "resume state has no `{key}` (was the model config changed?)"
                    ))
                })?;
                let v = tensor_values(t)?;
                if v.len() != s.range.len() {
                    return Err(Error::config(format!(
                        "resume state: `{key}` has {} values, the model needs {}",
                        v.len(),
                        s.range.len()
                    )));
                }
                buf[s.range.clone()].copy_from_slice(&v);
            }
        }
        self.opt.step = step;
        self.ema.updates = ema_updates;
        self.sync_vision()
    }

    /// Sets the number of data-parallel workers (a resumed run keeps its own).
    pub fn set_workers(&mut self, n: usize) {
        let len = self.layout.len();
        let net = &self.net;
        self.workers.resize_with(n.max(1), || Worker::new(net, len));
    }

    /// Multiply-adds of one training step's dense layers per sample (forward + backward).
    pub fn macs_per_sample(&self) -> f64 {
        let to = self.n_obs_steps;
        let vision = self
            .vision
            .as_ref()
            .map_or(0.0, |v| v.forward_macs(to, &self.image_sizes));
        3.0 * (self.net.forward_macs(1, self.horizon) + vision)
    }
}

/// One shard's inputs, as the network sees them.
pub struct ShardData {
    pub b: usize,
    pub sample: Vec<f32>,
    pub t: Vec<f32>,
    /// The condition rows (b, To, F); empty for an image policy, whose rows the engine's
    /// image encoder writes from `images` and `low`.
    pub cond: Vec<f32>,
    pub target: Vec<f32>,
    /// Per camera: the preprocessed images of the b * To observation steps, channel-last
    /// (b * To, h, w, 3), with h and w.
    pub images: Vec<(Vec<f32>, usize, usize)>,
    /// The normalized low-dim rows (b * To, low_dim) of an image policy.
    pub low: Vec<f32>,
    pub drop_seed: u64,
}

impl ShardData {
    /// A batch given as observations and actions (dataset units), through the policy's data
    /// side, drawing from `StdRng(seed)`.
    pub fn from_obs(
        policy: &Policy,
        obs: &crate::policy::ObsBatch,
        act: &Tensor,
        (seed, drop_seed): (u64, u64),
    ) -> Result<Self> {
        let mut rng = StdRng::seed_from_u64(seed);
        crate::nn::seed_dropout(drop_seed);
        let tb = policy.training_batch(obs, act, &mut rng, true)?;
        let (cond, images, low) = if tb.obs.images.is_empty() {
            let cond = policy.encode_prepared(&tb.obs, true)?;
            (tensor_values(&cond)?, vec![], vec![])
        } else {
            let images = tb
                .obs
                .images
                .iter()
                .map(|x| {
                    let (_, _, h, w) = x.dims4()?;
                    Ok((tensor_values(&x.permute((0, 2, 3, 1))?)?, h, w))
                })
                .collect::<Result<_>>()?;
            let low = match &tb.obs.low {
                Some(l) => tensor_values(l)?,
                None => vec![],
            };
            (vec![], images, low)
        };
        Ok(Self {
            b: act.dim(0)?,
            sample: tensor_values(&tb.noisy)?,
            t: tensor_values(&tb.timesteps)?,
            cond,
            target: tensor_values(&tb.target)?,
            images,
            low,
            drop_seed,
        })
    }

    /// The batch `idx` of `data` through the policy's data side (normalizer, image
    /// preprocessing, noise, timesteps), drawing from `StdRng(seed)`.
    pub fn from_dataset(
        policy: &Policy,
        data: &SequenceDataset,
        idx: &[usize],
        (seed, drop_seed): (u64, u64),
    ) -> Result<Self> {
        let batch = data.batch(idx)?;
        let (obs, act) = super::trainer::to_obs_batch(policy.config(), &batch, &Device::Cpu)?;
        Self::from_obs(policy, &obs, &act, (seed, drop_seed))
    }
}

/// One shard: returns (loss, samples, forward seconds); leaves its gradients in `w.grads`.
fn shard(
    net: &Network,
    params: &[f32],
    isa: Isa,
    vision: Option<&VisionNet>,
    d: &ShardData,
    w: &mut Worker,
) -> Result<(f64, usize, f64)> {
    let tp = Instant::now();
    let vision = match vision {
        Some(v) if !d.images.is_empty() => {
            let cams: Vec<CameraBatch> = d
                .images
                .iter()
                .map(|(px, h, wd)| CameraBatch {
                    pixels: px,
                    h: *h,
                    w: *wd,
                })
                .collect();
            let n = cams[0].pixels.len() / (3 * cams[0].h * cams[0].w).max(1);
            v.forward(isa, params, &cams, &d.low, n, &mut w.cond, &mut w.vision)?;
            Some(v)
        }
        Some(_) => {
            return Err(Error::input(
                "fast engine: an image policy's batch has no images",
            ))
        }
        None => {
            w.cond.clone_from(&d.cond);
            None
        }
    };
    let input = Input {
        b: d.b,
        sample: &d.sample,
        t: &d.t,
        cond: Some(&w.cond),
    };
    let mut mrng = MaskRng::new(d.drop_seed);
    net.forward(isa, params, &input, &mut w.tape, Some(&mut mrng))?;
    let pred = w.tape.pred();
    let n = pred.len() as f64;
    let mut loss = 0f64;
    let mut dpred = vec![0f32; pred.len()];
    for ((g, &p), &y) in dpred.iter_mut().zip(pred).zip(&d.target) {
        let e = p - y;
        loss += (e as f64) * (e as f64);
        *g = (2.0 * e as f64 / n) as f32;
    }
    let loss = loss / n;
    let t_fwd = tp.elapsed().as_secs_f64();
    w.grads.iter_mut().for_each(|g| *g = 0.0);
    net.backward(
        isa,
        params,
        &input,
        &dpred,
        &mut w.grads,
        &mut w.tape,
        vision.is_some(),
    )?;
    if let Some(v) = vision {
        v.backward(isa, params, w.tape.dcond(), &mut w.grads, &mut w.vision)?;
    }
    Ok((loss, d.b, t_fwd))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{CameraSpec, PolicyConfig};
    use crate::engine::gemm::Precision;
    use crate::model::ModelConfig;
    use crate::normalizer::{Affine, LinearNormalizer};
    use crate::policy::{randn, ObsBatch};
    use crate::vision::{PoolHead, VisionConfig};

    /// A tiny MTDP policy from two cameras (one random-cropped) and a low-dim entry, no dropout;
    /// the images are large enough for 2x2 feature maps (a softmax over one position passes no
    /// gradient).
    fn image_policy() -> PolicyConfig {
        let mut cfg = crate::presets::policy_config("tiny", "mtdp").unwrap();
        cfg.obs.cameras = vec![
            CameraSpec::new("image", 40, 40, Some((36, 36))),
            CameraSpec::new("wrist", 48, 40, None),
        ];
        cfg.obs.vision = Some(VisionConfig {
            pool: PoolHead::SpatialSoftmax {
                num_keypoints: 4,
                out_dim: 8,
                temperature: 1.0,
            },
            width: 16,
            ..Default::default()
        });
        let cond_dim = cfg.obs.feature_dim();
        let ModelConfig::Mtdp(m) = &mut cfg.model else {
            panic!("the tiny mtdp preset is not mtdp");
        };
        m.dims.cond_dim = cond_dim;
        m.dims.p_drop_attn = 0.0;
        m.dims.p_drop_emb = 0.0;
        cfg
    }

    /// A whole step of an image policy on the engine (two data-parallel shards, the image
    /// side prepared by the policy, the trunks on the engine) gives the gradients of candle's
    /// loss over the same batches, for every parameter: the transformer's and each camera's
    /// trunk and head.
    #[test]
    fn image_policy_step_matches_the_reference_engine() {
        let cfg = image_policy();
        let dev = Device::Cpu;
        let mut norm = LinearNormalizer::default();
        norm.insert("action", Affine::identity(cfg.action_dim, &dev).unwrap());
        for l in &cfg.obs.low_dim {
            norm.insert(l.name.clone(), Affine::identity(l.dim, &dev).unwrap());
        }
        let (policy, vm) = Policy::init_trainable(cfg.clone(), norm, 5, &dev).unwrap();
        let vars = crate::checkpoint::varmap_vars(&vm).unwrap();
        // every weight random, so the zero-initialised gates pass d(cond) back to the trunks
        let mut rng = StdRng::seed_from_u64(9);
        for (k, v) in &vars {
            let r = randn(&mut rng, v.dims(), &dev).unwrap();
            let r = match v.rank() {
                1 if k.ends_with(".weight") => r.affine(0.2, 1.0).unwrap(),
                1 => r.affine(0.2, 0.0).unwrap(),
                _ => {
                    let fan_in: usize = v.dims()[1..].iter().product();
                    r.affine((1.0 / fan_in as f64).sqrt(), 0.0).unwrap()
                }
            };
            v.set(&r).unwrap();
        }
        let isa = Isa::best(Precision::F32).unwrap();
        let mut fast = FastBackend::new(
            &policy,
            &vars,
            isa,
            2,
            AdamWConfig::default(),
            EmaConfig::default(),
        )
        .unwrap();
        let batch = |b: usize, rng: &mut StdRng| {
            let mut obs = ObsBatch::default();
            for c in &cfg.obs.cameras {
                let x = randn(rng, &[b, cfg.n_obs_steps, 3, c.height, c.width], &dev).unwrap();
                let x = x.affine(0.25, 0.5).unwrap().clamp(0f32, 1f32).unwrap();
                obs.images.insert(c.name.clone(), x);
            }
            for l in &cfg.obs.low_dim {
                let x = randn(rng, &[b, cfg.n_obs_steps, l.dim], &dev).unwrap();
                obs.low_dim.insert(l.name.clone(), x);
            }
            let act = randn(rng, &[b, cfg.horizon, cfg.action_dim], &dev).unwrap();
            (obs, act)
        };
        let shards = [batch(3, &mut rng), batch(2, &mut rng)];
        let seeds = [(11u64, 0u64), (12, 1)];
        let st = fast
            .compute_with(
                |k| ShardData::from_obs(&policy, &shards[k].0, &shards[k].1, seeds[k]),
                2,
            )
            .unwrap();
        // the reference: the sample-weighted mean of the shards' losses, one backward
        let mut loss: Option<Tensor> = None;
        for (k, (obs, act)) in shards.iter().enumerate() {
            let mut r = StdRng::seed_from_u64(seeds[k].0);
            let l = (policy.loss(obs, act, &mut r).unwrap() * (act.dim(0).unwrap() as f64 / 5.0))
                .unwrap();
            loss = Some(match loss {
                Some(a) => (a + l).unwrap(),
                None => l,
            });
        }
        let loss = loss.unwrap();
        let want_loss = loss.to_scalar::<f32>().unwrap() as f64;
        assert!(
            (st.loss - want_loss).abs() < 1e-5 * want_loss.max(1.0),
            "loss {} vs reference {want_loss}",
            st.loss
        );
        let grads = loss.backward().unwrap();
        let mut vision_params = 0;
        for s in fast.layout.slots() {
            let want = tensor_values(grads.get(vars[&s.name].as_tensor()).unwrap()).unwrap();
            let got = &fast.grads[s.range.clone()];
            let d = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            let scale = want.iter().map(|x| x.abs()).fold(1f32, f32::max);
            assert!(
                d / scale < 1e-4,
                "gradient of {} off by {} (relative)",
                s.name,
                d / scale
            );
            if s.name.starts_with("obs_encoder.") {
                vision_params += 1;
                assert!(
                    want.iter().any(|&x| x != 0.0) || s.name.ends_with(".pool.nets.bias"),
                    "{} has no gradient: the check would pass trivially",
                    s.name
                );
            }
        }
        // two trunks of 60 tensors, two heads of 4
        assert_eq!(vision_params, 2 * (60 + 4));
    }
}
