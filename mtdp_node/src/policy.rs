//! The policy: an observation window in, an action chunk out.
//!
//! [`Policy`] ties the pieces together: observation encoding (images through the vision
//! encoder, low-dim vectors through the normalizer), the noise network, the sampler and the
//! action un-normalization. The same code computes the training loss ([`Policy::loss`]), so
//! what is trained is exactly what is deployed.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

use crate::checkpoint::{seeded_var_builder, strict_var_builder, Checkpoint, StrictWeights};
use crate::config::PolicyConfig;
use crate::diffusion::{make_sampler, NoiseSchedule, PredictionType, SamplerSpec};
use crate::fast::FastModel;
use crate::model::NoiseModel;
use crate::normalizer::LinearNormalizer;
use crate::vision::obs_encoder::ObsEncoder;
use crate::vision::ImageNorm;
use crate::{Error, Result};

/// A batch of observation windows.
#[derive(Clone, Debug, Default)]
pub struct ObsBatch {
    /// Per camera name: (B, T, 3, H, W) f32 in [0, 1], H x W the camera's configured size.
    pub images: BTreeMap<String, Tensor>,
    /// Per low-dim key: (B, T, dim) in the raw (unnormalized) units.
    pub low_dim: BTreeMap<String, Tensor>,
}

/// Observations made ready for the image trunks ([`Policy::prepare_obs`]): the first To
/// steps of B windows, flattened to B * To rows.
#[derive(Clone, Debug)]
pub struct PreparedObs {
    pub b: usize,
    pub to: usize,
    /// Per camera: (B * To, 3, h, w), resized, cropped and mapped to the trunk's range.
    pub images: Vec<Tensor>,
    /// The low-dim entries, normalized and concatenated: (B * To, low_dim).
    pub low: Option<Tensor>,
}

/// Options of one prediction.
#[derive(Clone, Debug, Default)]
pub struct PredictOptions {
    /// Overrides the checkpoint's sampler.
    pub sampler: Option<SamplerSpec>,
    /// Seed of the initial noise and of stochastic sampler steps.
    pub seed: u64,
    /// The initial trajectory (B, horizon, action_dim) in normalized units; random if `None`.
    pub init_noise: Option<Tensor>,
    /// The noises of the stochastic sampler steps (K, B, horizon, action_dim), used in order
    /// instead of drawing them (K must equal the number of steps that take noise): replays a
    /// reference run that recorded its noises. Random if `None`.
    pub step_noises: Option<Tensor>,
}

/// What one prediction returns, in action units.
#[derive(Clone, Debug)]
pub struct ActionChunk {
    /// The executed steps [start, start+Ta) (start = To-1 unless the config says otherwise):
    /// (B, Ta, action_dim).
    pub action: Tensor,
    /// The whole predicted horizon: (B, horizon, action_dim).
    pub action_pred: Tensor,
}

/// The inputs of one denoising-loss evaluation ([`Policy::training_inputs`]).
pub struct TrainingInputs {
    /// (B, To, feature_dim).
    pub cond: Tensor,
    /// The noised normalized actions (B, horizon, action_dim).
    pub noisy: Tensor,
    /// (B,) u32.
    pub timesteps: Tensor,
    /// The noise (epsilon prediction) or the clean actions (sample prediction).
    pub target: Tensor,
}

/// [`TrainingInputs`] with the observations prepared but not encoded ([`Policy::training_batch`]).
pub struct TrainingBatch {
    pub obs: PreparedObs,
    pub noisy: Tensor,
    pub timesteps: Tensor,
    pub target: Tensor,
}

/// A policy, ready to predict (and, built over a `VarMap`, to train).
pub struct Policy {
    cfg: PolicyConfig,
    model: Box<dyn NoiseModel>,
    obs_encoder: Option<ObsEncoder>,
    normalizer: LinearNormalizer,
    schedule: NoiseSchedule,
    device: Device,
    /// The batch-1 fast copy of the network ([`crate::fast`]); set on inference policies.
    fast: Option<Box<dyn FastModel>>,
    /// How `fast` was built.
    fast_opts: Option<crate::fast::FastOptions>,
    /// The image encoder's checkpoint tensors (`obs_encoder.*`; they share the candle
    /// modules' storage), from which `fast_vision` is built.
    vision_tensors: BTreeMap<String, Tensor>,
    /// The engine copy of the image encoder ([`crate::fast::vision`]), used at inference with
    /// the fast path.
    fast_vision: Option<crate::fast::vision::FastVision>,
}

/// The image encoder's tensors (`obs_encoder.*`) of a checkpoint's (cheap clones: shared
/// storage).
fn vision_tensors<'a>(
    tensors: impl IntoIterator<Item = (&'a String, &'a Tensor)>,
) -> BTreeMap<String, Tensor> {
    tensors
        .into_iter()
        .filter(|(k, _)| k.starts_with("obs_encoder."))
        .map(|(k, t)| (k.clone(), t.clone()))
        .collect()
}

/// What stands in for a released candle network.
struct Released;

/// Why a policy whose candle network was released cannot build its fast copy again.
const RELEASED_NO_REBUILD: &str =
    "the candle network was released: the fast copy cannot be rebuilt";

impl NoiseModel for Released {
    fn forward_t(
        &self,
        _sample: &Tensor,
        _timestep: &Tensor,
        _cond: Option<&Tensor>,
        _train: bool,
    ) -> Result<Tensor> {
        Err(Error::input(
            "this policy serves one chunk at a time: its candle network was released to save \
             memory (batch 1 runs on the fast path; keep the network to run batches)",
        ))
    }

    fn fast(
        &self,
        _opts: &crate::fast::FastOptions,
    ) -> Result<Option<Box<dyn crate::fast::FastModel>>> {
        Err(Error::config(RELEASED_NO_REBUILD))
    }

    fn released(&self) -> bool {
        true
    }
}

/// Standard-normal tensor of `shape` drawn from `rng` (reproducible for a seed).
pub fn randn(rng: &mut impl Rng, shape: &[usize], device: &Device) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect();
    Ok(Tensor::from_vec(v, shape, device)?)
}

impl Policy {
    /// Builds the policy; weights from `vb` (`model.*`, `obs_encoder.*`), statistics from
    /// `normalizer` (which must hold `action` and every low-dim key).
    pub fn new(cfg: PolicyConfig, vb: VarBuilder, normalizer: LinearNormalizer) -> Result<Self> {
        cfg.validate()?;
        let device = vb.device().clone();
        let model = cfg.model.build(vb.pp("model"))?;
        let obs_encoder = if cfg.obs.has_images() {
            let mut enc = ObsEncoder::new(&cfg.obs, vb.pp("obs_encoder"))?;
            if enc.image_norm() == ImageNorm::Normalizer {
                for (i, c) in cfg.obs.cameras.iter().enumerate() {
                    let a = normalizer.get(&c.name).map_err(|_| {
                        Error::config(format!(
                            "camera `{}`: obs.vision.image_norm is `normalizer` but the \
                             normalizer has no entry `{}` (3 per-channel values)",
                            c.name, c.name
                        ))
                    })?;
                    enc.set_image_affine(i, &a.scale, &a.offset)?;
                }
            }
            Some(enc)
        } else {
            None
        };
        let act = normalizer.get("action")?;
        if act.dim() != cfg.action_dim {
            return Err(Error::config(format!(
                "normalizer `action` has {} dims, the policy's action_dim is {}",
                act.dim(),
                cfg.action_dim
            )));
        }
        for l in &cfg.obs.low_dim {
            let a = normalizer.get(&l.name)?;
            if a.dim() != l.dim {
                return Err(Error::config(format!(
                    "normalizer `{}` has {} dims, obs.low_dim says {}",
                    l.name,
                    a.dim(),
                    l.dim
                )));
            }
        }
        let schedule = NoiseSchedule::new(&cfg.schedule)?;
        Ok(Self {
            cfg,
            model,
            obs_encoder,
            normalizer,
            schedule,
            device,
            fast: None,
            vision_tensors: BTreeMap::new(),
            fast_vision: None,
            fast_opts: None,
        })
    }

    /// A freshly initialised, trainable policy: its variables live in the returned `VarMap`
    /// (initialised reproducibly from `seed`).
    pub fn init_trainable(
        cfg: PolicyConfig,
        normalizer: LinearNormalizer,
        seed: u64,
        device: &Device,
    ) -> Result<(Self, candle_nn::VarMap)> {
        let varmap = candle_nn::VarMap::new();
        let vb = seeded_var_builder(&varmap, seed, device);
        let policy = Self::new(cfg, vb, normalizer)?;
        Ok((policy, varmap))
    }

    /// A policy over plain tensors (inference only, no autograd bookkeeping), e.g. a snapshot
    /// of a trained `VarMap` (see [`crate::checkpoint::varmap_tensors`]).
    pub fn from_tensors(
        cfg: PolicyConfig,
        tensors: BTreeMap<String, Tensor>,
        normalizer: LinearNormalizer,
        device: &Device,
    ) -> Result<Self> {
        let vision_tensors = vision_tensors(&tensors);
        let weights = StrictWeights::new(tensors.into_iter().collect());
        let mut policy = Self::new(cfg, strict_var_builder(&weights, device), normalizer)?;
        weights
            .finish(&["model.", "obs_encoder."])
            .map_err(Error::config)?;
        policy.vision_tensors = vision_tensors;
        policy.enable_fast_path(None)?;
        Ok(policy)
    }

    /// Every tensor a checkpoint of this policy holds: the weights (`weights`, e.g. from
    /// [`crate::checkpoint::varmap_tensors`]) plus the normalizer statistics.
    pub fn checkpoint_tensors(
        &self,
        weights: BTreeMap<String, Tensor>,
    ) -> BTreeMap<String, Tensor> {
        let mut all = weights;
        all.extend(self.normalizer.to_tensors("normalizer."));
        all
    }

    /// Writes a self-describing checkpoint of this policy with the given weights.
    pub fn save(
        &self,
        path: &Path,
        weights: BTreeMap<String, Tensor>,
        extra: &BTreeMap<String, String>,
    ) -> Result<()> {
        Checkpoint::save(path, &self.cfg, &self.checkpoint_tensors(weights), extra)
    }

    /// Loads a checkpoint written by `mtdp train` or `mtdp import-dp`, checking every weight.
    pub fn load(path: &Path) -> Result<Self> {
        Self::load_with(path, None)
    }

    /// [`Self::load`] with the fast path built as `fast` says (default:
    /// [`crate::fast::FastOptions::default`]).
    pub fn load_with(path: &Path, fast: Option<crate::fast::FastOptions>) -> Result<Self> {
        let ck = Checkpoint::load(path, &Device::Cpu)?;
        Self::from_checkpoint_with(ck, path, fast)
    }

    /// Builds from an already-read checkpoint (`path` only names it in errors).
    pub fn from_checkpoint(ck: Checkpoint, path: &Path) -> Result<Self> {
        Self::from_checkpoint_with(ck, path, None)
    }

    fn from_checkpoint_with(
        ck: Checkpoint,
        path: &Path,
        fast: Option<crate::fast::FastOptions>,
    ) -> Result<Self> {
        let device = Device::Cpu;
        let normalizer = LinearNormalizer::from_tensors("normalizer.", ck.tensors.iter())
            .map_err(|e| Error::checkpoint(path, e.to_string()))?;
        let vision_tensors = vision_tensors(&ck.tensors);
        let weights = StrictWeights::new(ck.tensors);
        let vb = strict_var_builder(&weights, &device);
        let mut policy = Self::new(ck.config, vb, normalizer)
            .map_err(|e| Error::checkpoint(path, e.to_string()))?;
        policy.vision_tensors = vision_tensors;
        weights
            .finish(&["model.", "obs_encoder."])
            .map_err(|m| Error::checkpoint(path, m))?;
        policy.enable_fast_path(fast)?;
        Ok(policy)
    }

    /// Copies the network into the batch-1 fast path ([`crate::fast`]) used by
    /// [`Self::sample_actions`] at batch 1, built as `opts` says (default:
    /// [`crate::fast::FastOptions::default`]). Returns whether the network has one; does
    /// nothing when `opts.enabled` is false. Only for policies whose weights no longer change: a trainable
    /// policy keeps the candle path.
    pub fn enable_fast_path(&mut self, opts: Option<crate::fast::FastOptions>) -> Result<bool> {
        if self.reference_released() {
            return Err(Error::config(RELEASED_NO_REBUILD));
        }
        let opts = opts.unwrap_or_default();
        if !opts.enabled {
            self.fast = None;
            self.fast_vision = None;
            return Ok(false);
        }
        let opts = opts.with_threads(opts.threads);
        self.fast_vision = crate::fast::vision::FastVision::new(
            &self.cfg.obs,
            &self.vision_tensors,
            opts.threads,
        )?;
        self.fast = self.model.fast(&opts)?;
        self.fast_opts = self.fast.as_ref().map(|_| opts);
        Ok(self.fast.is_some())
    }

    /// Drops the fast copy: every forward goes through the candle modules. Does nothing once
    /// the candle network was released ([`Self::release_reference_network`]).
    pub fn disable_fast_path(&mut self) {
        if self.reference_released() {
            tracing::warn!("the candle network was released: keeping the fast path");
            return;
        }
        self.fast = None;
        self.fast_opts = None;
        self.fast_vision = None;
    }

    /// Frees the candle copy of the network and keeps only the fast copy, for a process that
    /// predicts one chunk at a time (the node): the weights are then held once instead of
    /// twice (the UNets hold ~1 GB of f32 weights). Afterwards batches larger than 1 fail with
    /// an error that says so. Errors when there is no fast copy to keep.
    pub fn release_reference_network(&mut self) -> Result<()> {
        if self.fast.is_none() {
            return Err(Error::config(
                "no fast copy of the network (fast path disabled?): the candle network is kept",
            ));
        }
        self.model = Box::new(Released);
        Ok(())
    }

    /// The engine copy of the image encoder that inference uses with the fast path (None
    /// without cameras, with BatchNorm trunks or without the fast path).
    pub fn fast_vision(&self) -> Option<&crate::fast::vision::FastVision> {
        self.fast_vision.as_ref()
    }

    /// Whether [`Self::release_reference_network`] was called.
    pub fn reference_released(&self) -> bool {
        self.model.released()
    }

    /// How the fast copy was built (None without one).
    pub fn fast_options(&self) -> Option<crate::fast::FastOptions> {
        self.fast_opts
    }

    /// The fast copy of the network, when enabled.
    pub fn fast_model(&self) -> Option<&dyn FastModel> {
        self.fast.as_deref()
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    pub fn normalizer(&self) -> &LinearNormalizer {
        &self.normalizer
    }

    pub fn schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }

    pub fn model(&self) -> &dyn NoiseModel {
        self.model.as_ref()
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The condition (B, To, feature_dim) from the first To steps of each window:
    /// [`Self::prepare_obs`] then [`Self::encode_prepared`].
    pub fn encode_obs(
        &self,
        obs: &ObsBatch,
        train: bool,
        rng: Option<&mut StdRng>,
    ) -> Result<Tensor> {
        let prep = self.prepare_obs(obs, train, rng)?;
        self.encode_prepared(&prep, train)
    }

    /// Everything of [`Self::encode_obs`] before the image trunks: the first To steps of each
    /// window, the low-dim entries normalized, the images preprocessed (resized, cropped, with
    /// the random crops drawn from `rng` when `train`, and mapped to the trunk's range).
    pub fn prepare_obs(
        &self,
        obs: &ObsBatch,
        train: bool,
        rng: Option<&mut StdRng>,
    ) -> Result<PreparedObs> {
        let to = self.cfg.n_obs_steps;
        let mut batch = None;
        let mut check = |name: &str, t: &Tensor, inner: &[usize]| -> Result<usize> {
            let d = t.dims();
            let ok = d.len() == 2 + inner.len() && d[1] >= to && &d[2..] == inner;
            if !ok {
                return Err(Error::input(format!(
                    "observation `{name}` has shape {d:?}, expected (B, >= {to}, {})",
                    inner
                        .iter()
                        .map(|x| x.to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                )));
            }
            match batch {
                Some(b) if b != d[0] => {
                    return Err(Error::input(format!(
                        "observation `{name}` has batch {} but others have {b}",
                        d[0]
                    )))
                }
                _ => batch = Some(d[0]),
            }
            Ok(d[0])
        };
        let mut lows = vec![];
        for l in &self.cfg.obs.low_dim {
            let t = obs.low_dim.get(&l.name).ok_or_else(|| {
                Error::input(format!(
                    "observation `{}` (low-dim, {} values) is missing",
                    l.name, l.dim
                ))
            })?;
            check(&l.name, t, &[l.dim])?;
            let t = t.narrow(1, 0, to)?.to_dtype(DType::F32)?;
            lows.push(self.normalizer.get(&l.name)?.normalize(&t)?);
        }
        let mut cams = vec![];
        for c in &self.cfg.obs.cameras {
            let t = obs.images.get(&c.name).ok_or_else(|| {
                Error::input(format!(
                    "observation `{}` (camera, 3x{}x{}) is missing",
                    c.name, c.height, c.width
                ))
            })?;
            check(&c.name, t, &[3, c.height, c.width])?;
            cams.push(t.narrow(1, 0, to)?.to_dtype(DType::F32)?);
        }
        let b = batch.ok_or_else(|| Error::input("the observation has no entries"))?;
        let low = if lows.is_empty() {
            None
        } else {
            Some(Tensor::cat(&lows, 2)?.reshape((b * to, ()))?)
        };
        let images = match &self.obs_encoder {
            None => vec![],
            Some(enc) => {
                let flat: Vec<Tensor> = cams
                    .iter()
                    .map(|t| {
                        let d = t.dims();
                        Ok(t.reshape((b * to, d[2], d[3], d[4]))?)
                    })
                    .collect::<Result<_>>()?;
                let rng = rng.map(|r| r as &mut dyn rand::RngCore);
                enc.preprocess_cameras(&flat, train, rng)?
            }
        };
        Ok(PreparedObs { b, to, images, low })
    }

    /// The condition (B, To, feature_dim) of prepared observations (the image trunks run here).
    pub fn encode_prepared(&self, prep: &PreparedObs, train: bool) -> Result<Tensor> {
        let (b, to) = (prep.b, prep.to);
        match &self.obs_encoder {
            None => match &prep.low {
                Some(l) => Ok(l.reshape((b, to, ()))?),
                None => Err(Error::input("the observation has no low-dim entries")),
            },
            Some(_) if !train && self.fast_vision.is_some() => {
                let fv = self
                    .fast_vision
                    .as_ref()
                    .ok_or_else(|| Error::input("no fast vision"))?;
                let rows = fv.encode(&prep.images, prep.low.as_ref(), b * to)?;
                Ok(Tensor::from_vec(
                    rows,
                    (b, to, self.cfg.obs.feature_dim()),
                    &self.device,
                )?)
            }
            Some(enc) => {
                let f = enc.encode_preprocessed(&prep.images, prep.low.as_ref(), train)?;
                Ok(f.reshape((b, to, ()))?)
            }
        }
    }

    /// Predicts an action chunk for each observation window of the batch.
    pub fn predict(&self, obs: &ObsBatch, opts: &PredictOptions) -> Result<ActionChunk> {
        let cond = self.encode_obs(obs, false, None)?;
        self.sample_actions(&cond, opts)
    }

    /// The reverse diffusion from a given condition (B, To, F).
    pub fn sample_actions(&self, cond: &Tensor, opts: &PredictOptions) -> Result<ActionChunk> {
        let b = cond.dim(0)?;
        let (h, da) = (self.cfg.horizon, self.cfg.action_dim);
        let spec = opts
            .sampler
            .clone()
            .unwrap_or_else(|| self.cfg.sampler.clone());
        let mut sampler = make_sampler(&self.schedule, &spec)?;
        let mut rng = StdRng::seed_from_u64(opts.seed);
        let mut x = match &opts.init_noise {
            Some(n) => {
                if n.dims() != [b, h, da] {
                    return Err(Error::input(format!(
                        "init_noise has shape {:?}, expected ({b}, {h}, {da})",
                        n.dims()
                    )));
                }
                n.to_dtype(DType::F32)?
            }
            None => randn(&mut rng, &[b, h, da], &self.device)?,
        };
        let steps: Vec<usize> = sampler.timesteps().to_vec();
        if let Some(sn) = &opts.step_noises {
            let k = (0..steps.len()).filter(|&i| sampler.needs_noise(i)).count();
            if sn.dims() != [k, b, h, da] {
                return Err(Error::input(format!(
                    "step_noises has shape {:?}, expected ({k}, {b}, {h}, {da}): {k} of the \
                     sampler's {} steps take noise",
                    sn.dims(),
                    steps.len()
                )));
            }
        }
        let mut noise_idx = 0;
        // batch 1 runs on the fast copy of the network when there is one
        let mut session = match (&self.fast, b) {
            (Some(fast), 1) => {
                let cond_v = cond.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
                Some(fast.session(Some(&cond_v))?)
            }
            _ => None,
        };
        let mut fast_out = vec![0f32; h * da];
        for (i, &t) in steps.iter().enumerate() {
            let out = match session.as_mut() {
                Some(s) => {
                    s.forward(&x.flatten_all()?.to_vec1::<f32>()?, t as f32, &mut fast_out)?;
                    Tensor::from_slice(&fast_out, (1, h, da), &self.device)?
                }
                None => {
                    let tt = Tensor::full(t as f32, b, &self.device)?;
                    self.model.forward(&x, &tt, Some(cond))?
                }
            };
            let noise = if sampler.needs_noise(i) {
                let n = match &opts.step_noises {
                    Some(sn) => sn.get(noise_idx)?.to_dtype(DType::F32)?,
                    None => randn(&mut rng, &[b, h, da], &self.device)?,
                };
                noise_idx += 1;
                Some(n)
            } else {
                None
            };
            x = sampler.step(&out, i, &x, noise.as_ref())?;
        }
        let action_pred = self.normalizer.get("action")?.unnormalize(&x)?;
        let action = action_pred.narrow(1, self.cfg.action_start(), self.cfg.n_action_steps)?;
        Ok(ActionChunk {
            action,
            action_pred,
        })
    }

    /// The denoising loss of one batch: `obs` windows (their first To steps are used) and
    /// `action` (B, horizon, action_dim) in action units. Mean squared error over every element
    /// (in diffusion_policy's observation-as-condition mode nothing is masked out).
    pub fn loss(&self, obs: &ObsBatch, action: &Tensor, rng: &mut StdRng) -> Result<Tensor> {
        self.loss_t(obs, action, rng, true)
    }

    /// [`Self::loss`] with training-time randomness (dropout, random crops) on or off.
    pub fn loss_t(
        &self,
        obs: &ObsBatch,
        action: &Tensor,
        rng: &mut StdRng,
        train: bool,
    ) -> Result<Tensor> {
        let ti = self.training_inputs(obs, action, rng, train)?;
        let pred = self
            .model
            .forward_t(&ti.noisy, &ti.timesteps, Some(&ti.cond), train)?;
        Ok((pred - ti.target)?.sqr()?.mean_all()?)
    }

    /// What one denoising-loss evaluation feeds the network: the encoded condition (with the
    /// vision encoder's graph while training), the noised normalized actions, the random
    /// timesteps and the regression target. Draws the noise and timesteps from `rng` (in the
    /// order [`Self::loss_t`] always has).
    pub fn training_inputs(
        &self,
        obs: &ObsBatch,
        action: &Tensor,
        rng: &mut StdRng,
        train: bool,
    ) -> Result<TrainingInputs> {
        let tb = self.training_batch(obs, action, rng, train)?;
        Ok(TrainingInputs {
            cond: self.encode_prepared(&tb.obs, train)?,
            noisy: tb.noisy,
            timesteps: tb.timesteps,
            target: tb.target,
        })
    }

    /// [`Self::training_inputs`] before the image trunks: the prepared observations instead
    /// of the condition (the same draws from `rng`, in the same order).
    pub fn training_batch(
        &self,
        obs: &ObsBatch,
        action: &Tensor,
        rng: &mut StdRng,
        train: bool,
    ) -> Result<TrainingBatch> {
        let prep = self.prepare_obs(obs, train, Some(rng))?;
        let naction = self
            .normalizer
            .get("action")?
            .normalize(&action.to_dtype(DType::F32)?)?;
        let (b, h, da) = naction.dims3()?;
        if h != self.cfg.horizon || da != self.cfg.action_dim {
            return Err(Error::input(format!(
                "action batch has shape {:?}, expected (B, {}, {})",
                naction.dims(),
                self.cfg.horizon,
                self.cfg.action_dim
            )));
        }
        let noise = randn(rng, &[b, h, da], &self.device)?;
        let n_t = self.schedule.config().num_train_timesteps;
        let ts: Vec<u32> = (0..b).map(|_| rng.gen_range(0..n_t as u32)).collect();
        let timesteps = Tensor::from_vec(ts, b, &self.device)?;
        let noisy = self.schedule.add_noise(&naction, &noise, &timesteps)?;
        let target = match self.cfg.schedule.prediction_type {
            PredictionType::Epsilon => noise,
            PredictionType::Sample => naction,
        };
        Ok(TrainingBatch {
            obs: prep,
            noisy,
            timesteps,
            target,
        })
    }
}
