//! Low-dimensional observations: `sensor_msgs/JointState` positions or
//! `std_msgs/Float32MultiArray` data to one `f32` vector of the policy's low-dim size.

use super::{check_finite, ConvertError};
use crate::msg::sensor_msgs::JointState;
use crate::msg::std_msgs::Float32MultiArray;

/// Picks positions from `js`: by name in the order of `names`, or every position in message
/// order when `names` is empty. The result must have `dim` values, all finite.
pub fn lowdim_from_joint_state(
    js: &JointState,
    names: &[String],
    dim: usize,
) -> Result<Vec<f32>, ConvertError> {
    let values: Vec<f64> = if names.is_empty() {
        js.position.clone()
    } else {
        if js.name.len() != js.position.len() {
            return Err(ConvertError::NamePositionMismatch {
                names: js.name.len(),
                positions: js.position.len(),
            });
        }
        names
            .iter()
            .map(|n| {
                js.name
                    .iter()
                    .position(|m| m == n)
                    .map(|i| js.position[i])
                    .ok_or_else(|| ConvertError::MissingJoint(n.clone()))
            })
            .collect::<Result<_, _>>()?
    };
    if values.len() != dim {
        return Err(ConvertError::WrongLength {
            expected: dim,
            got: values.len(),
        });
    }
    check_finite(&values)?;
    Ok(values.into_iter().map(|v| v as f32).collect())
}

/// The data of `arr` after `layout.data_offset`; it must hold exactly `dim` finite values.
pub fn lowdim_from_multiarray(
    arr: &Float32MultiArray,
    dim: usize,
) -> Result<Vec<f32>, ConvertError> {
    let off = arr.layout.data_offset as usize;
    let values = arr.data.get(off..).ok_or_else(|| {
        ConvertError::Invalid(format!(
            "data_offset {off} is past the data ({} values)",
            arr.data.len()
        ))
    })?;
    if values.len() != dim {
        return Err(ConvertError::WrongLength {
            expected: dim,
            got: values.len(),
        });
    }
    check_finite(values)?;
    Ok(values.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn js() -> JointState {
        JointState {
            name: vec!["a".into(), "b".into(), "c".into()],
            position: vec![1.0, 2.0, 3.0],
            ..Default::default()
        }
    }

    #[test]
    fn by_name_and_in_order() {
        let names: Vec<String> = vec!["c".into(), "a".into()];
        assert_eq!(
            lowdim_from_joint_state(&js(), &names, 2).unwrap(),
            vec![3.0, 1.0]
        );
        assert_eq!(
            lowdim_from_joint_state(&js(), &[], 3).unwrap(),
            vec![1.0, 2.0, 3.0]
        );
    }

    #[test]
    fn errors() {
        let names: Vec<String> = vec!["c".into(), "z".into()];
        assert_eq!(
            lowdim_from_joint_state(&js(), &names, 2),
            Err(ConvertError::MissingJoint("z".into()))
        );
        assert_eq!(
            lowdim_from_joint_state(&js(), &[], 2),
            Err(ConvertError::WrongLength {
                expected: 2,
                got: 3
            })
        );
        let mut m = js();
        m.position[1] = f64::NAN;
        assert!(matches!(
            lowdim_from_joint_state(&m, &[], 3),
            Err(ConvertError::NotFinite { index: 1, .. })
        ));
        let mut m = js();
        m.position.pop();
        assert!(matches!(
            lowdim_from_joint_state(&m, &["a".into()], 1),
            Err(ConvertError::NamePositionMismatch {
                names: 3,
                positions: 2
            })
        ));
    }

    #[test]
    fn multiarray() {
        let mut a = Float32MultiArray {
            data: vec![9.0, 1.0, 2.0],
            ..Default::default()
        };
        a.layout.data_offset = 1;
        assert_eq!(lowdim_from_multiarray(&a, 2).unwrap(), vec![1.0, 2.0]);
        assert!(lowdim_from_multiarray(&a, 3).is_err());
        a.data[2] = f32::INFINITY;
        assert!(matches!(
            lowdim_from_multiarray(&a, 2),
            Err(ConvertError::NotFinite { index: 1, .. })
        ));
        a.layout.data_offset = 5;
        assert!(matches!(
            lowdim_from_multiarray(&a, 2),
            Err(ConvertError::Invalid(_))
        ));
    }
}
