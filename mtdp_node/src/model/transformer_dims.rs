//! The sizes every transformer family shares (DP-Transformer, MTDP, DP-DiT), flattened into
//! each family's config so that configs and checkpoints keep diffusion_policy's flat argument
//! names (`n_emb: 256`, not `dims: {n_emb: 256}`).

use serde::{Deserialize, Serialize};

/// Token, width and dropout sizes of a transformer noise model (`TransformerForDiffusion`'s
/// argument names; the defaults are its defaults).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct TransformerDims {
    /// Action dimension of the noisy sample.
    pub input_dim: usize,
    pub output_dim: usize,
    /// Action tokens (the prediction horizon).
    pub horizon: usize,
    pub n_obs_steps: usize,
    /// Per-step observation feature size; 0 = no observation condition.
    pub cond_dim: usize,
    #[serde(default = "d_n_layer")]
    pub n_layer: usize,
    #[serde(default = "d_n_head")]
    pub n_head: usize,
    #[serde(default = "d_n_emb")]
    pub n_emb: usize,
    #[serde(default)]
    pub p_drop_emb: f64,
    #[serde(default)]
    pub p_drop_attn: f64,
}

fn d_n_layer() -> usize {
    8
}
fn d_n_head() -> usize {
    4
}
fn d_n_emb() -> usize {
    256
}

impl TransformerDims {
    /// Condition tokens of the encoder-decoder families: the time token plus one per
    /// observation step when observation-conditioned.
    pub fn memory_tokens(&self) -> usize {
        1 + if self.cond_dim > 0 {
            self.n_obs_steps
        } else {
            0
        }
    }
}
