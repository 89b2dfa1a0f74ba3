//! # msg_bridge: ROS 2 messages for the MTDP node, without a ROS installation
//!
//! - [`msg`]: serde types that serialize to exactly the same CDR (XCDR1) bytes as the ROS 2
//!   messages they mirror (field order and types follow the `.msg` files; byte arrays use
//!   `serde_bytes`). Names follow the ROS packages: `msg::builtin_interfaces::Time`,
//!   `msg::sensor_msgs::Image`, ...
//! - [`convert`]: conversions between those messages and the plain `Vec<f32>` tensors the policy
//!   consumes and produces (images to CHW [0, 1], joint states to low-dim vectors, action chunks
//!   to `JointTrajectory`). Every conversion checks its input and returns a [`ConvertError`]
//!   naming the problem.
//!
//! The crate has no tensor-library dependency on purpose: it stays cheap to build and to use
//! from tools and tests; the node wraps the `Vec<f32>` it returns into tensors.
//!
//! With the `ros2` feature every message type implements `ros2_client::Message`.

pub mod convert;
pub mod msg;

pub use convert::ConvertError;
