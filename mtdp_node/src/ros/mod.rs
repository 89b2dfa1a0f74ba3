//! The ROS 2 node `mtdp_node`: serves a checkpoint in a receding-horizon loop over DDS.
//!
//! - [`args`]: the ROS command-line grammar and parameter files;
//! - [`params`]: the parameter set (names are a contract), validation, declared values;
//! - [`clock`]: system time or simulated time from `/clock` (`use_sim_time`);
//! - [`lifecycle`]: the managed-node state machine (configure, activate, ...);
//! - [`limits`]: the safety limits on published actions (clamp or reject);
//! - [`obs_buffer`]: the last To observation steps, matched by stamp, staleness checks;
//! - [`worker`]: the inference thread and its schedule, behind the [`worker::ChunkPredictor`]
//!   trait;
//! - [`param_services`]: the rcl_interfaces parameter services in rmw_cyclonedds' layout;
//! - [`policy_predictor`]: that trait on the real [`crate::policy::Policy`];
//! - [`node`]: DDS glue (subscriptions, publisher, `~/reset`, `/diagnostics`, rosout).

pub mod args;
pub mod clock;
pub mod lifecycle;
pub mod limits;
pub mod node;
pub mod obs_buffer;
pub mod param_services;
pub mod params;
pub mod policy_predictor;
pub mod worker;
