//! Serde mirrors of the ROS 2 messages the node exchanges.
//!
//! Field order and field types follow the ROS 2 Jazzy `.msg` / `.srv` definitions exactly, so
//! a CDR (XCDR1) serializer such as `cdr-encoding` (what ros2-client / RustDDS use) produces the
//! same bytes as rmw_cyclonedds or rmw_fastrtps. Byte arrays (`uint8[]`) are `serde_bytes`
//! (serialized as one block instead of element by element). Every type implements
//! [`RosType`], which names its ROS package and type (`sensor_msgs` / `Image` becomes the DDS
//! type `sensor_msgs::msg::dds_::Image_`).

use serde::{Deserialize, Serialize};

/// The ROS package and type name of a message (e.g. `("sensor_msgs", "Image")`).
pub trait RosType {
    const PACKAGE: &'static str;
    const NAME: &'static str;
}

macro_rules! ros_type {
    ($t:ty, $pkg:literal, $name:literal) => {
        impl RosType for $t {
            const PACKAGE: &'static str = $pkg;
            const NAME: &'static str = $name;
        }
        #[cfg(feature = "ros2")]
        impl ros2_client::Message for $t {}
    };
}

/// builtin_interfaces: time stamps and durations.
pub mod builtin_interfaces {
    use super::*;

    /// `builtin_interfaces/Time`: seconds and nanoseconds since the epoch (or the clock start).
    #[derive(
        Serialize, Deserialize, Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash,
    )]
    pub struct Time {
        pub sec: i32,
        pub nanosec: u32,
    }
    ros_type!(Time, "builtin_interfaces", "Time");

    impl Time {
        /// From seconds (f64); the nanoseconds are rounded, negative values clamp to 0.
        pub fn from_secs_f64(t: f64) -> Self {
            let t = t.max(0.0);
            let mut sec = t.floor();
            let mut ns = ((t - sec) * 1e9).round();
            if ns >= 1e9 {
                sec += 1.0;
                ns -= 1e9;
            }
            Self {
                sec: sec.min(i32::MAX as f64) as i32,
                nanosec: ns as u32,
            }
        }
        /// As seconds.
        pub fn as_secs_f64(&self) -> f64 {
            self.sec as f64 + self.nanosec as f64 * 1e-9
        }
        /// As nanoseconds.
        pub fn as_nanos(&self) -> i64 {
            self.sec as i64 * 1_000_000_000 + self.nanosec as i64
        }
        /// From nanoseconds (negative values clamp to 0).
        pub fn from_nanos(ns: i64) -> Self {
            let ns = ns.max(0);
            Self {
                sec: (ns / 1_000_000_000).min(i32::MAX as i64) as i32,
                nanosec: (ns % 1_000_000_000) as u32,
            }
        }
    }

    /// `builtin_interfaces/Duration`.
    #[derive(
        Serialize, Deserialize, Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash,
    )]
    pub struct Duration {
        pub sec: i32,
        pub nanosec: u32,
    }
    ros_type!(Duration, "builtin_interfaces", "Duration");

    impl Duration {
        /// From seconds (f64); sub-nanosecond parts are rounded. Negative durations use the
        /// ROS convention (`sec` negative, `nanosec` in [0, 1e9)).
        pub fn from_secs_f64(t: f64) -> Self {
            let total = (t * 1e9).round() as i64;
            Self {
                sec: total.div_euclid(1_000_000_000) as i32,
                nanosec: total.rem_euclid(1_000_000_000) as u32,
            }
        }
        pub fn as_secs_f64(&self) -> f64 {
            self.sec as f64 + self.nanosec as f64 * 1e-9
        }
    }
}

/// std_msgs: headers and multi-arrays.
pub mod std_msgs {
    use super::builtin_interfaces::Time;
    use super::*;

    /// `std_msgs/Header`.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
    pub struct Header {
        pub stamp: Time,
        pub frame_id: String,
    }
    ros_type!(Header, "std_msgs", "Header");

    /// `std_msgs/MultiArrayDimension`.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
    pub struct MultiArrayDimension {
        pub label: String,
        pub size: u32,
        pub stride: u32,
    }
    ros_type!(MultiArrayDimension, "std_msgs", "MultiArrayDimension");

    /// `std_msgs/MultiArrayLayout`.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
    pub struct MultiArrayLayout {
        pub dim: Vec<MultiArrayDimension>,
        pub data_offset: u32,
    }
    ros_type!(MultiArrayLayout, "std_msgs", "MultiArrayLayout");

    /// `std_msgs/Float32MultiArray` (note: it has no header, so it carries no time stamp).
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
    pub struct Float32MultiArray {
        pub layout: MultiArrayLayout,
        pub data: Vec<f32>,
    }
    ros_type!(Float32MultiArray, "std_msgs", "Float32MultiArray");
}

/// sensor_msgs: camera images and joint states.
pub mod sensor_msgs {
    use super::std_msgs::Header;
    use super::*;

    /// `sensor_msgs/Image`.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
    pub struct Image {
        pub header: Header,
        pub height: u32,
        pub width: u32,
        /// e.g. `rgb8`, `bgr8`, `rgba8`, `bgra8`, `mono8`.
        pub encoding: String,
        pub is_bigendian: u8,
        /// Row length in bytes (at least width x bytes per pixel; rows may be padded).
        pub step: u32,
        #[serde(with = "serde_bytes")]
        pub data: Vec<u8>,
    }
    ros_type!(Image, "sensor_msgs", "Image");

    /// `sensor_msgs/JointState`.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
    pub struct JointState {
        pub header: Header,
        pub name: Vec<String>,
        pub position: Vec<f64>,
        pub velocity: Vec<f64>,
        pub effort: Vec<f64>,
    }
    ros_type!(JointState, "sensor_msgs", "JointState");
}

/// trajectory_msgs: joint trajectories (the action chunks).
pub mod trajectory_msgs {
    use super::builtin_interfaces::Duration;
    use super::std_msgs::Header;
    use super::*;

    /// `trajectory_msgs/JointTrajectoryPoint`.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
    pub struct JointTrajectoryPoint {
        pub positions: Vec<f64>,
        pub velocities: Vec<f64>,
        pub accelerations: Vec<f64>,
        pub effort: Vec<f64>,
        pub time_from_start: Duration,
    }
    ros_type!(
        JointTrajectoryPoint,
        "trajectory_msgs",
        "JointTrajectoryPoint"
    );

    /// `trajectory_msgs/JointTrajectory`.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
    pub struct JointTrajectory {
        pub header: Header,
        pub joint_names: Vec<String>,
        pub points: Vec<JointTrajectoryPoint>,
    }
    ros_type!(JointTrajectory, "trajectory_msgs", "JointTrajectory");
}

/// diagnostic_msgs: the `/diagnostics` topic.
pub mod diagnostic_msgs {
    use super::std_msgs::Header;
    use super::*;

    /// `diagnostic_msgs/KeyValue`.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
    pub struct KeyValue {
        pub key: String,
        pub value: String,
    }
    ros_type!(KeyValue, "diagnostic_msgs", "KeyValue");

    /// `diagnostic_msgs/DiagnosticStatus`.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
    pub struct DiagnosticStatus {
        /// One of [`DiagnosticStatus::OK`], `WARN`, `ERROR`, `STALE`.
        pub level: u8,
        pub name: String,
        pub message: String,
        pub hardware_id: String,
        pub values: Vec<KeyValue>,
    }
    ros_type!(DiagnosticStatus, "diagnostic_msgs", "DiagnosticStatus");

    impl DiagnosticStatus {
        pub const OK: u8 = 0;
        pub const WARN: u8 = 1;
        pub const ERROR: u8 = 2;
        pub const STALE: u8 = 3;

        /// The value of `key`, if present.
        pub fn value(&self, key: &str) -> Option<&str> {
            self.values
                .iter()
                .find(|kv| kv.key == key)
                .map(|kv| kv.value.as_str())
        }
    }

    /// `diagnostic_msgs/DiagnosticArray`.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
    pub struct DiagnosticArray {
        pub header: Header,
        pub status: Vec<DiagnosticStatus>,
    }
    ros_type!(DiagnosticArray, "diagnostic_msgs", "DiagnosticArray");
}

/// rosgraph_msgs: the simulated clock (`/clock`, read when `use_sim_time` is true).
pub mod rosgraph_msgs {
    use super::builtin_interfaces::Time;
    use super::*;

    /// `rosgraph_msgs/Clock`: the current simulated time.
    #[derive(Serialize, Deserialize, Clone, Copy, Debug, Default, PartialEq, Eq)]
    pub struct Clock {
        pub clock: Time,
    }
    ros_type!(Clock, "rosgraph_msgs", "Clock");
}

/// lifecycle_msgs: the managed-node protocol (`~/change_state`, `~/get_state`,
/// `~/get_available_states`, `~/get_available_transitions`, `~/transition_event`).
pub mod lifecycle_msgs {
    use super::*;

    /// `lifecycle_msgs/State`.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq, Eq)]
    pub struct State {
        pub id: u8,
        pub label: String,
    }
    ros_type!(State, "lifecycle_msgs", "State");

    impl State {
        pub const PRIMARY_STATE_UNKNOWN: u8 = 0;
        pub const PRIMARY_STATE_UNCONFIGURED: u8 = 1;
        pub const PRIMARY_STATE_INACTIVE: u8 = 2;
        pub const PRIMARY_STATE_ACTIVE: u8 = 3;
        pub const PRIMARY_STATE_FINALIZED: u8 = 4;
        pub const TRANSITION_STATE_CONFIGURING: u8 = 10;
        pub const TRANSITION_STATE_CLEANINGUP: u8 = 11;
        pub const TRANSITION_STATE_SHUTTINGDOWN: u8 = 12;
        pub const TRANSITION_STATE_ACTIVATING: u8 = 13;
        pub const TRANSITION_STATE_DEACTIVATING: u8 = 14;
        pub const TRANSITION_STATE_ERRORPROCESSING: u8 = 15;
    }

    /// `lifecycle_msgs/Transition`.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq, Eq)]
    pub struct Transition {
        pub id: u8,
        pub label: String,
    }
    ros_type!(Transition, "lifecycle_msgs", "Transition");

    impl Transition {
        pub const TRANSITION_CREATE: u8 = 0;
        pub const TRANSITION_CONFIGURE: u8 = 1;
        pub const TRANSITION_CLEANUP: u8 = 2;
        pub const TRANSITION_ACTIVATE: u8 = 3;
        pub const TRANSITION_DEACTIVATE: u8 = 4;
        pub const TRANSITION_UNCONFIGURED_SHUTDOWN: u8 = 5;
        pub const TRANSITION_INACTIVE_SHUTDOWN: u8 = 6;
        pub const TRANSITION_ACTIVE_SHUTDOWN: u8 = 7;
        pub const TRANSITION_DESTROY: u8 = 8;
    }

    /// `lifecycle_msgs/TransitionDescription`.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq, Eq)]
    pub struct TransitionDescription {
        pub transition: Transition,
        pub start_state: State,
        pub goal_state: State,
    }
    ros_type!(
        TransitionDescription,
        "lifecycle_msgs",
        "TransitionDescription"
    );

    /// `lifecycle_msgs/TransitionEvent` (published on `~/transition_event`).
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq, Eq)]
    pub struct TransitionEvent {
        /// Nanoseconds.
        pub timestamp: u64,
        pub transition: Transition,
        pub start_state: State,
        pub goal_state: State,
    }
    ros_type!(TransitionEvent, "lifecycle_msgs", "TransitionEvent");

    /// `lifecycle_msgs/ChangeState` request.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq, Eq)]
    pub struct ChangeStateRequest {
        pub transition: Transition,
    }
    ros_type!(ChangeStateRequest, "lifecycle_msgs", "ChangeState_Request");

    /// `lifecycle_msgs/ChangeState` response.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq, Eq)]
    pub struct ChangeStateResponse {
        pub success: bool,
    }
    ros_type!(
        ChangeStateResponse,
        "lifecycle_msgs",
        "ChangeState_Response"
    );

    /// The empty request of `GetState`, `GetAvailableStates` and `GetAvailableTransitions`
    /// (one placeholder byte on the wire, as ROS 2's IDL generator gives empty structures).
    #[derive(Serialize, Deserialize, Clone, Copy, Debug, Default, PartialEq, Eq)]
    pub struct EmptyRequest {
        pub structure_needs_at_least_one_member: u8,
    }
    ros_type!(EmptyRequest, "lifecycle_msgs", "GetState_Request");

    /// `lifecycle_msgs/GetState` response.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq, Eq)]
    pub struct GetStateResponse {
        pub current_state: State,
    }
    ros_type!(GetStateResponse, "lifecycle_msgs", "GetState_Response");

    /// `lifecycle_msgs/GetAvailableStates` response.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq, Eq)]
    pub struct GetAvailableStatesResponse {
        pub available_states: Vec<State>,
    }
    ros_type!(
        GetAvailableStatesResponse,
        "lifecycle_msgs",
        "GetAvailableStates_Response"
    );

    /// `lifecycle_msgs/GetAvailableTransitions` response (also `~/get_transition_graph`).
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq, Eq)]
    pub struct GetAvailableTransitionsResponse {
        pub available_transitions: Vec<TransitionDescription>,
    }
    ros_type!(
        GetAvailableTransitionsResponse,
        "lifecycle_msgs",
        "GetAvailableTransitions_Response"
    );
}

/// std_srvs: the `Trigger` service (the node's `~/reset`).
pub mod std_srvs {
    use super::*;

    /// `std_srvs/Trigger` request. The `.srv` request is empty; ROS 2's IDL generator gives
    /// empty structures one `uint8 structure_needs_at_least_one_member` field, which is on the
    /// wire, so it is here too.
    #[derive(Serialize, Deserialize, Clone, Copy, Debug, Default, PartialEq, Eq)]
    pub struct TriggerRequest {
        pub structure_needs_at_least_one_member: u8,
    }
    ros_type!(TriggerRequest, "std_srvs", "Trigger_Request");

    /// `std_srvs/Trigger` response.
    #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq, Eq)]
    pub struct TriggerResponse {
        pub success: bool,
        pub message: String,
    }
    ros_type!(TriggerResponse, "std_srvs", "Trigger_Response");
}

#[cfg(test)]
mod tests {
    use super::builtin_interfaces::{Duration, Time};
    use super::diagnostic_msgs::*;
    use super::sensor_msgs::*;
    use super::std_msgs::*;
    use super::std_srvs::*;
    use super::trajectory_msgs::*;
    use cdr_encoding::{from_bytes, to_vec};
    use serde::{de::DeserializeOwned, Serialize};

    type LE = byteorder::LittleEndian;

    fn roundtrip<T: Serialize + DeserializeOwned + PartialEq + std::fmt::Debug>(v: &T) -> Vec<u8> {
        let bytes = to_vec::<T, LE>(v).expect("serialize");
        let (back, used) = from_bytes::<T, LE>(&bytes).expect("deserialize");
        assert_eq!(&back, v);
        assert_eq!(used, bytes.len());
        bytes
    }

    fn header() -> Header {
        Header {
            stamp: Time { sec: 1, nanosec: 2 },
            frame_id: "ab".into(),
        }
    }

    #[test]
    fn image_bytes_match_ros2_cdr() {
        // Hand-derived from the XCDR1 rules (little endian, primitives aligned to their size,
        // strings = u32 length incl. NUL + bytes + NUL, sequences = u32 count + elements), the
        // bytes rclpy's `serialize_message` gives after its 4-byte encapsulation header.
        let img = Image {
            header: header(),
            height: 1,
            width: 2,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 6,
            data: vec![1, 2, 3, 4, 5, 6],
        };
        let expected: Vec<u8> = vec![
            1, 0, 0, 0, 2, 0, 0, 0, // stamp
            3, 0, 0, 0, b'a', b'b', 0, // frame_id "ab"
            0, // pad to 4
            1, 0, 0, 0, 2, 0, 0, 0, // height, width
            5, 0, 0, 0, b'r', b'g', b'b', b'8', 0, // encoding
            0, // is_bigendian
            0, 0, // pad to 4
            6, 0, 0, 0, // step
            6, 0, 0, 0, 1, 2, 3, 4, 5, 6, // data
        ];
        assert_eq!(roundtrip(&img), expected);
    }

    #[test]
    fn trajectory_bytes_match_ros2_cdr() {
        let traj = JointTrajectory {
            header: Header::default(),
            joint_names: vec!["x".into()],
            points: vec![JointTrajectoryPoint {
                positions: vec![1.5],
                time_from_start: Duration {
                    sec: 0,
                    nanosec: 100_000_000,
                },
                ..Default::default()
            }],
        };
        let mut expected: Vec<u8> = vec![
            0, 0, 0, 0, 0, 0, 0, 0, // stamp
            1, 0, 0, 0, 0, // frame_id ""
            0, 0, 0, // pad
            1, 0, 0, 0, 2, 0, 0, 0, b'x', 0, // joint_names
            0, 0, // pad
            1, 0, 0, 0, // 1 point
            1, 0, 0, 0, // positions count (offset 32)
        ];
        expected.extend_from_slice(&1.5f64.to_le_bytes()); // offset 36 -> f64 aligned to 8 = 40?
                                                           // f64 alignment in XCDR1 is 8 (relative to the data start): offset 36 needs 4 pad bytes.
        let pos = expected.len() - 8;
        expected.splice(pos..pos, [0u8; 4]);
        expected.extend_from_slice(&[0, 0, 0, 0]); // velocities
        expected.extend_from_slice(&[0, 0, 0, 0]); // accelerations
        expected.extend_from_slice(&[0, 0, 0, 0]); // effort
        expected.extend_from_slice(&[0, 0, 0, 0, 0x00, 0xe1, 0xf5, 0x05]); // 0 s, 1e8 ns
        assert_eq!(roundtrip(&traj), expected);
    }

    #[test]
    fn all_types_roundtrip() {
        roundtrip(&JointState {
            header: header(),
            name: vec!["a".into(), "bb".into()],
            position: vec![1.0, -2.0],
            velocity: vec![],
            effort: vec![0.5],
        });
        roundtrip(&Float32MultiArray {
            layout: MultiArrayLayout {
                dim: vec![MultiArrayDimension {
                    label: "x".into(),
                    size: 3,
                    stride: 3,
                }],
                data_offset: 0,
            },
            data: vec![1.0, 2.0, f32::MAX],
        });
        roundtrip(&DiagnosticArray {
            header: header(),
            status: vec![DiagnosticStatus {
                level: DiagnosticStatus::WARN,
                name: "n".into(),
                message: "m".into(),
                hardware_id: "".into(),
                values: vec![KeyValue {
                    key: "k".into(),
                    value: "v".into(),
                }],
            }],
        });
        assert_eq!(roundtrip(&TriggerRequest::default()), vec![0]);
        let r = roundtrip(&TriggerResponse {
            success: true,
            message: "ok".into(),
        });
        assert_eq!(r, vec![1, 0, 0, 0, 3, 0, 0, 0, b'o', b'k', 0]);
        // rosgraph_msgs/Clock: sec (i32), nanosec (u32)
        let c = roundtrip(&super::rosgraph_msgs::Clock {
            clock: Time {
                sec: 3,
                nanosec: 500,
            },
        });
        assert_eq!(c, vec![3, 0, 0, 0, 0xf4, 1, 0, 0]);
        // lifecycle_msgs/ChangeState request: Transition {id: u8, label: string}
        use super::lifecycle_msgs::*;
        let r = roundtrip(&ChangeStateRequest {
            transition: Transition {
                id: Transition::TRANSITION_ACTIVATE,
                label: "activate".into(),
            },
        });
        assert_eq!(&r[..8], &[3, 0, 0, 0, 9, 0, 0, 0]);
        roundtrip(&GetAvailableTransitionsResponse {
            available_transitions: vec![TransitionDescription::default()],
        });
        roundtrip(&TransitionEvent {
            timestamp: 5,
            ..Default::default()
        });
    }

    #[test]
    fn time_conversions() {
        let t = Time::from_secs_f64(12.25);
        assert_eq!(
            t,
            Time {
                sec: 12,
                nanosec: 250_000_000
            }
        );
        assert_eq!(Time::from_nanos(t.as_nanos()), t);
        assert_eq!(Time::from_secs_f64(0.9999999999).nanosec, 0);
        assert_eq!(Time::from_secs_f64(0.9999999999).sec, 1);
        let d = Duration::from_secs_f64(-0.25);
        assert_eq!(
            d,
            Duration {
                sec: -1,
                nanosec: 750_000_000
            }
        );
        assert!((d.as_secs_f64() + 0.25).abs() < 1e-12);
    }
}
