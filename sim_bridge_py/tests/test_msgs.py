"""Wire format of the ROS 2 message types (rmw_cyclonedds / ros2-client compatible, XCDR1)."""

import struct
from dataclasses import dataclass, field

import numpy as np
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import sequence, uint8, uint32

from sim_bridge_py import msgs
from sim_bridge_py.transport.base import ImageData, TrajectoryData
from sim_bridge_py.transport.cyclone import from_wire, to_wire


@dataclass
class _SlowImage(IdlStruct, typename="test::SlowImage"):
    header: msgs.Header = field(default_factory=msgs.Header)
    height: uint32 = 0
    width: uint32 = 0
    encoding: str = ""
    is_bigendian: uint8 = 0
    step: uint32 = 0
    data: sequence[uint8] = field(default_factory=list)


def test_type_names_are_ros2_mangled():
    assert msgs.Image.__idl_typename__ == "sensor_msgs::msg::dds_::Image_"
    assert msgs.Header.__idl_typename__ == "std_msgs::msg::dds_::Header_"
    assert msgs.Time.__idl_typename__ == "builtin_interfaces::msg::dds_::Time_"
    assert msgs.JointState.__idl_typename__ == "sensor_msgs::msg::dds_::JointState_"
    assert msgs.JointTrajectory.__idl_typename__ == "trajectory_msgs::msg::dds_::JointTrajectory_"
    assert msgs.JointTrajectoryPoint.__idl_typename__ == "trajectory_msgs::msg::dds_::JointTrajectoryPoint_"
    assert msgs.Duration.__idl_typename__ == "builtin_interfaces::msg::dds_::Duration_"
    assert msgs.TriggerRequestWire.__idl_typename__ == "std_srvs::srv::dds_::Trigger_Request_"
    assert msgs.TriggerResponseWire.__idl_typename__ == "std_srvs::srv::dds_::Trigger_Response_"


def test_image_bytes_fast_path_is_byte_identical_to_sequence_uint8():
    img = np.random.default_rng(0).integers(0, 255, (5, 7, 3), dtype=np.uint8)
    hdr = msgs.Header(stamp=msgs.Time(12, 345), frame_id="top")
    fast = msgs.Image(header=hdr, height=5, width=7, encoding="rgb8", step=21, data=img.tobytes()).serialize()
    slow = _SlowImage(header=hdr, height=5, width=7, encoding="rgb8", step=21, data=img.ravel().tolist()).serialize()
    assert fast == slow
    assert fast[:4] == b"\x00\x01\x00\x00"  # CDR little endian = XCDR1 encapsulation
    back = msgs.Image.deserialize(fast)
    assert back.data == img.tobytes()


def test_trigger_wire_layout_has_16_byte_request_header():
    req = msgs.TriggerRequestWire(client_guid=0x0102030405060708, sequence_number=5).serialize()
    assert req[:4] == b"\x00\x01\x00\x00"
    body = req[4:]
    assert struct.unpack("<Qq", body[:16]) == (0x0102030405060708, 5)
    assert body[16:17] == b"\x00"  # structure_needs_at_least_one_member
    resp = msgs.TriggerResponseWire(client_guid=1, sequence_number=2, success=True, message="ok").serialize()[4:]
    assert struct.unpack("<Qq?", resp[:17]) == (1, 2, True)
    # string at offset 20 (4-aligned): length 3 incl. NUL
    assert struct.unpack("<I", resp[20:24]) == (3,) and resp[24:27] == b"ok\x00"


def test_joint_state_field_order():
    m = msgs.JointState(header=msgs.Header(), name=["a"], position=[1.0], velocity=[], effort=[])
    b = m.serialize()[4:]
    # stamp (8) + frame_id "" (4 len + 1 NUL, padded to 16) then name seq count
    assert struct.unpack("<ii", b[:8]) == (0, 0)
    assert struct.unpack("<I", b[8:12]) == (1,)
    assert struct.unpack("<I", b[16:20]) == (1,)  # name sequence length


def test_neutral_roundtrip():
    img = np.arange(96 * 96 * 3, dtype=np.uint32).astype(np.uint8).reshape(96, 96, 3)
    wire = to_wire("image", ImageData(stamp_ns=1_500_000_001, frame_id="top", image=img))
    assert wire.step == 96 * 3 and wire.height == 96 and wire.width == 96 and wire.encoding == "rgb8"
    back = from_wire("image", msgs.Image.deserialize(wire.serialize()))
    assert back.stamp_ns == 1_500_000_001 and np.array_equal(back.image, img)
    traj = TrajectoryData(stamp_ns=7, joint_names=["action_x", "action_y"],
                          positions=np.array([[1.0, 2.0], [3.0, 4.0]]),
                          times_from_start_ns=np.array([0, 100_000_000]))
    w = to_wire("trajectory", traj)
    assert w.points[1].time_from_start == msgs.Duration(0, 100_000_000)
    t2 = from_wire("trajectory", msgs.JointTrajectory.deserialize(w.serialize()))
    assert np.array_equal(t2.positions, traj.positions) and not t2.ragged
    assert t2.point_times_ns().tolist() == [7, 100_000_007]
