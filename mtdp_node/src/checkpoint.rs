//! The self-describing checkpoint: one safetensors file holding
//!
//! - the weights, named as the reference PyTorch `state_dict`s: `model.*` (the noise network),
//!   `obs_encoder.*` (the image encoder, when there is one), and
//!   `normalizer.params_dict.<key>.{scale,offset}` (the normalizer statistics);
//! - in its metadata, `mtdp.format` (= [`FORMAT`]) and `mtdp.config`, the full
//!   [`PolicyConfig`] as JSON (model family and variant, sampler, horizon / To / Ta, observation
//!   spec, action dim), plus free-form `mtdp.*` entries (training step, source file...).
//!
//! Loading checks every weight's name and shape against the network the config describes and
//! reports *all* mismatches at once.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;
use std::sync::Mutex;

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;

use crate::config::PolicyConfig;
use crate::{Error, Result};

/// The value of the `mtdp.format` metadata entry.
pub const FORMAT: &str = "mtdp-policy-v1";

/// Reference buffers that are not parameters (they are recomputed), accepted and ignored.
const IGNORED_SUFFIXES: &[&str] = &["model.mask", "model.memory_mask", "model._dummy_variable"];

/// A checkpoint in memory: the tensors and the metadata.
pub struct Checkpoint {
    pub config: PolicyConfig,
    pub tensors: HashMap<String, Tensor>,
    pub metadata: BTreeMap<String, String>,
}

impl Checkpoint {
    /// Reads and parses a checkpoint file (weights stay on `device`).
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::Io {
            path: path.into(),
            source: e,
        })?;
        let ckerr = |m: String| Error::checkpoint(path, m);
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| ckerr(format!("not a safetensors file ({e}); is it truncated or a PyTorch .ckpt? (convert .ckpt files with `mtdp import-dp`)")))?;
        let metadata: BTreeMap<String, String> = meta
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        match metadata.get("mtdp.format") {
            Some(f) if f == FORMAT => {}
            Some(f) => return Err(ckerr(format!("unsupported checkpoint format `{f}` (this build reads `{FORMAT}`)"))),
            None => return Err(ckerr("no `mtdp.format` metadata: not an mtdp checkpoint (convert diffusion_policy .ckpt files with `mtdp import-dp`)".into())),
        }
        let cfg_json = metadata
            .get("mtdp.config")
            .ok_or_else(|| ckerr("metadata has no `mtdp.config`".into()))?;
        let config: PolicyConfig = serde_json::from_str(cfg_json)
            .map_err(|e| ckerr(format!("invalid `mtdp.config`: {e}")))?;
        config.validate().map_err(|e| ckerr(e.to_string()))?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, device)
            .map_err(|e| ckerr(format!("cannot read the tensors: {e}")))?;
        Ok(Self {
            config,
            tensors,
            metadata,
        })
    }

    /// Writes `tensors` and `config` (plus `extra` metadata, keys prefixed `mtdp.`).
    pub fn save(
        path: &Path,
        config: &PolicyConfig,
        tensors: &BTreeMap<String, Tensor>,
        extra: &BTreeMap<String, String>,
    ) -> Result<()> {
        let mut meta: HashMap<String, String> = extra
            .iter()
            .map(|(k, v)| (format!("mtdp.{k}"), v.clone()))
            .collect();
        meta.insert("mtdp.format".into(), FORMAT.into());
        meta.insert(
            "mtdp.config".into(),
            serde_json::to_string(config)
                .map_err(|e| Error::config(format!("cannot serialise config: {e}")))?,
        );
        let data: Vec<(String, Tensor)> = tensors
            .iter()
            .map(|(k, t)| Ok((k.clone(), t.to_dtype(DType::F32)?.contiguous()?)))
            .collect::<Result<_>>()?;
        if let Some(dir) = path.parent() {
            if !dir.as_os_str().is_empty() {
                std::fs::create_dir_all(dir).map_err(|e| Error::Io {
                    path: dir.into(),
                    source: e,
                })?;
            }
        }
        // write to a temporary file then rename, so a crash never leaves a half-written checkpoint
        let tmp = path.with_extension("safetensors.tmp");
        safetensors::tensor::serialize_to_file(
            data.iter().map(|(k, t)| (k.as_str(), t)),
            Some(meta),
            &tmp,
        )
        .map_err(|e| Error::checkpoint(path, format!("cannot write: {e}")))?;
        std::fs::rename(&tmp, path).map_err(|e| Error::Io {
            path: path.into(),
            source: e,
        })?;
        Ok(())
    }
}

/// A VarBuilder backend over a tensor map that records every name and shape the network asks
/// for, so that all mismatches can be reported together (see [`StrictWeights::finish`]).
pub struct StrictWeights {
    tensors: HashMap<String, Tensor>,
    problems: Mutex<Vec<String>>,
    used: Mutex<BTreeSet<String>>,
}

impl StrictWeights {
    pub fn new(tensors: HashMap<String, Tensor>) -> std::sync::Arc<Self> {
        std::sync::Arc::new(Self {
            tensors,
            problems: Mutex::new(vec![]),
            used: Mutex::new(BTreeSet::new()),
        })
    }

    /// After the network is built: fails listing missing weights, shape mismatches and weights
    /// in the file that nothing uses (under the given `prefixes`).
    pub fn finish(&self, prefixes: &[&str]) -> std::result::Result<(), String> {
        let mut problems = self.problems.lock().map(|p| p.clone()).unwrap_or_default();
        let used = self.used.lock().map(|u| u.clone()).unwrap_or_default();
        let mut unexpected: Vec<&String> = self
            .tensors
            .keys()
            .filter(|k| prefixes.iter().any(|p| k.starts_with(p)))
            .filter(|k| !used.contains(*k) && !IGNORED_SUFFIXES.iter().any(|s| k.ends_with(s)))
            .collect();
        unexpected.sort();
        for k in unexpected {
            problems.push(format!(
                "unexpected weight `{k}` {:?} (not used by this model config)",
                self.tensors[k].dims()
            ));
        }
        if problems.is_empty() {
            Ok(())
        } else {
            let n = problems.len();
            let shown: Vec<String> = problems.into_iter().take(20).collect();
            let more = if n > 20 {
                format!("; ... and {} more", n - 20)
            } else {
                String::new()
            };
            Err(format!(
                "{n} weight mismatch(es): {}{more}",
                shown.join("; ")
            ))
        }
    }
}

struct Shared(std::sync::Arc<StrictWeights>);

impl SimpleBackend for Shared {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let w = &self.0;
        if let Ok(mut u) = w.used.lock() {
            u.insert(name.to_string());
        }
        match w.tensors.get(name) {
            Some(t) if t.shape() == &s => t.to_dtype(dtype)?.to_device(dev),
            Some(t) => {
                if let Ok(mut p) = w.problems.lock() {
                    p.push(format!(
                        "`{name}` has shape {:?}, the model expects {:?}",
                        t.dims(),
                        s.dims()
                    ));
                }
                Tensor::zeros(s, dtype, dev)
            }
            None => {
                if let Ok(mut p) = w.problems.lock() {
                    p.push(format!("missing weight `{name}` {:?}", s.dims()));
                }
                Tensor::zeros(s, dtype, dev)
            }
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.0.tensors.get(name) {
            Some(t) => t.to_dtype(dtype)?.to_device(dev),
            None => candle_core::bail!("missing weight `{name}`"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.tensors.contains_key(name)
    }
}

/// A VarBuilder that reads from `weights` and records mismatches instead of failing early.
pub fn strict_var_builder(
    weights: &std::sync::Arc<StrictWeights>,
    device: &Device,
) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(Shared(weights.clone())),
        DType::F32,
        device.clone(),
    )
}
