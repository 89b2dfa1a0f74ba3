//! What the binaries take from the environment (the library reads none of it): the fast
//! path's options and the ROS domain settings. Shared by `mtdp` and `mtdp_node`
//! (`#[path]`-included).

use anyhow::{anyhow, bail, Result};
use mtdp::fast::{FastOptions, KernelIsa};

fn var(k: &str) -> Option<String> {
    std::env::var(k).ok().filter(|v| !v.trim().is_empty())
}

/// [`FastOptions::default`] with `MTDP_THREADS` (else `RAYON_NUM_THREADS`) threads,
/// `MTDP_WEIGHTS` (`f32`, `f16`), `MTDP_FAST=0` (no fast path) and `MTDP_ISA` (`avx512`,
/// `avx2`, `portable`); a bad value is an error naming the variable.
#[allow(dead_code)] // each binary uses its part
pub fn fast_options() -> Result<FastOptions> {
    let mut o = FastOptions::default();
    if let Some(v) = var("MTDP_WEIGHTS") {
        o.weights = v
            .trim()
            .parse()
            .map_err(|e: mtdp::Error| anyhow!("MTDP_WEIGHTS: {e}"))?;
    }
    for k in ["MTDP_THREADS", "RAYON_NUM_THREADS"] {
        if let Some(v) = var(k) {
            match v.trim().parse::<usize>() {
                Ok(n) if n > 0 => {
                    o.threads = n;
                    break;
                }
                _ => bail!("{k} = `{v}`: expected a positive number of threads"),
            }
        }
    }
    if let Some(v) = var("MTDP_FAST") {
        o.enabled = !matches!(v.trim(), "0" | "off" | "false");
    }
    if let Some(v) = var("MTDP_ISA") {
        o.kernels = Some(
            KernelIsa::parse(v.trim())
                .ok_or_else(|| anyhow!("MTDP_ISA = `{v}`: expected avx512, avx2 or portable"))?,
        );
    }
    Ok(o)
}

/// The command-line arguments after the program name; one that is not UTF-8 is an error naming
/// its position (instead of the panic of `std::env::args`).
#[allow(dead_code)]
pub fn args() -> Result<Vec<String>> {
    std::env::args_os()
        .skip(1)
        .enumerate()
        .map(|(i, a)| {
            a.into_string()
                .map_err(|a| anyhow!("argument {} ({a:?}) is not valid UTF-8", i + 1))
        })
        .collect()
}

/// The domain id from `ROS_DOMAIN_ID` (0 when unset).
#[allow(dead_code)]
pub fn domain_id() -> Result<u16> {
    match var("ROS_DOMAIN_ID") {
        None => Ok(0),
        Some(s) => match s.trim().parse::<u16>() {
            Ok(d) if d <= 232 => Ok(d),
            _ => bail!("ROS_DOMAIN_ID `{s}`: expected an integer in 0..=232"),
        },
    }
}

/// Whether discovery stays on this host (`ROS_LOCALHOST_ONLY=1` or
/// `ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`).
#[allow(dead_code)]
pub fn localhost_only() -> bool {
    var("ROS_LOCALHOST_ONLY").is_some_and(|v| v == "1")
        || var("ROS_AUTOMATIC_DISCOVERY_RANGE").is_some_and(|v| v.eq_ignore_ascii_case("localhost"))
}
