//! Forward-pass parity of every network family with a PyTorch forward in eval mode:
//! DP-Transformer and DP-UNet with diffusion_policy's own modules, and MTDP (its 4 variants and
//! a self-attention condition encoder), DP-DiT and MUDP with their PyTorch ports in
//! `benches/torch_models.py` (`port_*.safetensors`, made by
//! `scripts/fixtures/make_port_fixtures.py` with random values in every weight).

mod common;

use candle_core::Device;
use common::{assert_close, load_fixture, with_prefix};
use mtdp::checkpoint::{strict_var_builder, StrictWeights};
use mtdp::model::{dp_transformer, dp_unet, ModelConfig};

fn run(name: &str, build: impl Fn(&serde_json::Value) -> ModelConfig, cond_key: &str) {
    let (ts, md) = load_fixture(name);
    let cfg_json: serde_json::Value = serde_json::from_str(&md["config"]).expect("config json");
    let cfg = build(&cfg_json);
    let weights = StrictWeights::new(with_prefix(&ts, "model."));
    let model = cfg
        .build(strict_var_builder(&weights, &Device::Cpu).pp("model"))
        .expect("build");
    weights.finish(&["model."]).expect("every weight matches");
    let sample = &ts["input.sample"];
    let t = &ts["input.timestep"];
    let mut cond = ts[cond_key].clone();
    if cond.rank() == 2 {
        cond = cond.unsqueeze(1).unwrap();
    }
    let out = model.forward(sample, t, Some(&cond)).expect("forward");
    assert_close(&out, &ts["output"], 1e-4, name);
}

fn transformer(v: &serde_json::Value) -> ModelConfig {
    ModelConfig::DpTransformer(
        serde_json::from_value::<dp_transformer::Config>(v.clone()).expect("cfg"),
    )
}

/// The Rust `ModelConfig` a port fixture carries (tagged by `family`), checked to be of
/// `family` (and `variant`, for MTDP).
fn port_config(family: &str, variant: Option<&str>) -> impl Fn(&serde_json::Value) -> ModelConfig {
    let (family, variant) = (family.to_string(), variant.map(str::to_string));
    move |v| {
        let cfg = serde_json::from_str::<ModelConfig>(&v.to_string()).expect("ModelConfig json");
        assert_eq!(cfg.family(), family, "{v}");
        assert_eq!(cfg.variant(), variant, "{v}");
        cfg
    }
}

fn port(name: &str, family: &str, variant: Option<&str>) {
    run(
        &format!("port_{name}.safetensors"),
        port_config(family, variant),
        "input.cond",
    );
}

fn unet(v: &serde_json::Value) -> ModelConfig {
    let mut v = v.clone();
    v["n_obs_steps"] = 1.into();
    ModelConfig::DpUnet(serde_json::from_value::<dp_unet::Config>(v).expect("cfg"))
}

#[test]
fn dp_transformer_causal_mlp_condition_encoder() {
    run(
        "dp_transformer_causal_mlpcond.safetensors",
        transformer,
        "input.cond",
    );
}

#[test]
fn dp_transformer_noncausal_transformer_condition_encoder() {
    run(
        "dp_transformer_noncausal_enc2.safetensors",
        transformer,
        "input.cond",
    );
}

#[test]
fn dp_unet_film_scale_and_bias() {
    run("dp_unet_film_scale.safetensors", unet, "input.global_cond");
}

#[test]
fn dp_unet_film_bias_only() {
    run("dp_unet_film_bias.safetensors", unet, "input.global_cond");
}

#[test]
fn mtdp_port_m_self_attention() {
    port("mtdp_m_self_attention", "mtdp", Some("m_self_attention"));
}

#[test]
fn mtdp_port_m_cross_attention() {
    port("mtdp_m_cross_attention", "mtdp", Some("m_cross_attention"));
}

#[test]
fn mtdp_port_dit_self_attention() {
    port(
        "mtdp_dit_self_attention",
        "mtdp",
        Some("dit_self_attention"),
    );
}

#[test]
fn mtdp_port_dit_cross_attention() {
    port(
        "mtdp_dit_cross_attention",
        "mtdp",
        Some("dit_cross_attention"),
    );
}

#[test]
fn mtdp_port_noncausal_transformer_condition_encoder() {
    port("mtdp_enc1", "mtdp", Some("m_self_attention"));
}

#[test]
fn dp_dit_port() {
    port("dp_dit", "dp_dit", None);
}

#[test]
fn mudp_port() {
    port("mudp", "mudp", None);
}
