//! Conversions between ROS 2 messages and the policy's plain `f32` tensors.
//!
//! - [`image`]: `sensor_msgs/Image` to a CHW RGB `f32` image in [0, 1] of a target size;
//! - [`lowdim`]: `sensor_msgs/JointState` or `std_msgs/Float32MultiArray` to a low-dim vector;
//! - [`trajectory`]: an action chunk (Ta x dim) to `trajectory_msgs/JointTrajectory`.
//!
//! Every function validates its input and fails with a [`ConvertError`] that says what is
//! wrong; none of them panics on malformed messages.

pub mod image;
pub mod lowdim;
pub mod trajectory;

pub use image::{image_to_chw, ImageTensor};
pub use lowdim::{lowdim_from_joint_state, lowdim_from_multiarray};
pub use trajectory::chunk_to_trajectory;

/// Why a message could not be converted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConvertError {
    #[error("unsupported image encoding `{0}` (supported: rgb8, bgr8, rgba8, bgra8, mono8)")]
    UnknownEncoding(String),
    #[error("image is empty ({width}x{height})")]
    EmptyImage { width: u32, height: u32 },
    #[error("image step {step} is shorter than width x bytes per pixel ({needed})")]
    StepTooSmall { step: u32, needed: u64 },
    #[error("image data has {len} bytes, step x height needs {needed}")]
    DataTooShort { len: usize, needed: u64 },
    #[error("target size {0}x{1} is empty")]
    EmptyTarget(usize, usize),
    #[error("joint `{0}` is not in the message")]
    MissingJoint(String),
    #[error("message has {names} names but {positions} positions")]
    NamePositionMismatch { names: usize, positions: usize },
    #[error("expected {expected} values, got {got}")]
    WrongLength { expected: usize, got: usize },
    #[error("value {index} is not finite ({value})")]
    NotFinite { index: usize, value: f64 },
    #[error("{0}")]
    Invalid(String),
}

/// Checks that every value is finite; the error gives the first bad index.
pub(crate) fn check_finite<T: Copy + Into<f64>>(values: &[T]) -> Result<(), ConvertError> {
    match values.iter().position(|v| !(*v).into().is_finite()) {
        Some(index) => Err(ConvertError::NotFinite {
            index,
            value: values[index].into(),
        }),
        None => Ok(()),
    }
}
