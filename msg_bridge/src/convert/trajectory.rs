//! An action chunk (Ta x dim, row-major `f32`) to `trajectory_msgs/JointTrajectory`.
//!
//! Point `i` has `time_from_start = i / rate_hz`: the header stamp is the time of the first
//! action, so the first point starts at 0.

use super::{check_finite, ConvertError};
use crate::msg::builtin_interfaces::{Duration, Time};
use crate::msg::std_msgs::Header;
use crate::msg::trajectory_msgs::{JointTrajectory, JointTrajectoryPoint};

/// Builds the trajectory of `actions` (`ta` rows of `joint_names.len()` values).
pub fn chunk_to_trajectory(
    actions: &[f32],
    ta: usize,
    joint_names: &[String],
    rate_hz: f64,
    stamp: Time,
    frame_id: &str,
) -> Result<JointTrajectory, ConvertError> {
    let dim = joint_names.len();
    if dim == 0 || ta == 0 {
        return Err(ConvertError::Invalid(format!(
            "empty action chunk ({ta} steps x {dim} joint names)"
        )));
    }
    if actions.len() != ta * dim {
        return Err(ConvertError::WrongLength {
            expected: ta * dim,
            got: actions.len(),
        });
    }
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(ConvertError::Invalid(format!(
            "control rate must be positive, got {rate_hz}"
        )));
    }
    check_finite(actions)?;
    let points = actions
        .chunks_exact(dim)
        .enumerate()
        .map(|(i, row)| JointTrajectoryPoint {
            positions: row.iter().map(|&v| v as f64).collect(),
            time_from_start: Duration::from_secs_f64(i as f64 / rate_hz),
            ..Default::default()
        })
        .collect();
    Ok(JointTrajectory {
        header: Header {
            stamp,
            frame_id: frame_id.to_string(),
        },
        joint_names: joint_names.to_vec(),
        points,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunk_layout_and_timing() {
        let names: Vec<String> = vec!["action_x".into(), "action_y".into()];
        let acts = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let stamp = Time { sec: 5, nanosec: 0 };
        let t = chunk_to_trajectory(&acts, 3, &names, 10.0, stamp, "base").unwrap();
        assert_eq!(t.header.stamp, stamp);
        assert_eq!(t.header.frame_id, "base");
        assert_eq!(t.joint_names, names);
        assert_eq!(t.points.len(), 3);
        assert_eq!(t.points[2].positions, vec![5.0, 6.0]);
        assert_eq!(t.points[0].time_from_start, Duration::default());
        assert_eq!(
            t.points[2].time_from_start,
            Duration {
                sec: 0,
                nanosec: 200_000_000
            }
        );
    }

    #[test]
    fn errors() {
        let names: Vec<String> = vec!["a".into()];
        let st = Time::default();
        assert!(matches!(
            chunk_to_trajectory(&[1.0, 2.0], 3, &names, 10.0, st, ""),
            Err(ConvertError::WrongLength {
                expected: 3,
                got: 2
            })
        ));
        assert!(matches!(
            chunk_to_trajectory(&[1.0, f32::NAN], 2, &names, 10.0, st, ""),
            Err(ConvertError::NotFinite { index: 1, .. })
        ));
        assert!(chunk_to_trajectory(&[1.0], 1, &names, 0.0, st, "").is_err());
        assert!(chunk_to_trajectory(&[], 0, &[], 10.0, st, "").is_err());
    }
}
