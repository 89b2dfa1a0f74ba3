"""ROS 2 message types as Cyclone DDS IDL structs (wire-compatible with rmw_cyclonedds / ros2-client).

Type names follow the ROS 2 DDS mangling `pkg::msg::dds_::Type_`; field order is exactly the one of the
ROS 2 message definitions.  Everything is "final" (plain CDR); writers and readers are forced to XCDR1.

`sequence<uint8>` fields (Image.data) are declared as `bytes`: Cyclone's Python IDL serialises `bytes`
as a 4-byte length followed by the raw bytes, which is byte-identical to CDR `sequence<uint8>` but avoids
the per-element struct packing of `sequence[uint8]` (about 100x faster for a 96x96x3 image).
"""

from dataclasses import dataclass, field

from cyclonedds.idl import IdlStruct
from cyclonedds.idl._machinery import BytesMachine, StructMachine
from cyclonedds.idl.types import float64, int32, int64, sequence, uint8, uint32, uint64


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
class Duration(IdlStruct, typename="builtin_interfaces::msg::dds_::Duration_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header = field(default_factory=Header)
    height: uint32 = 0
    width: uint32 = 0
    encoding: str = ""
    is_bigendian: uint8 = 0
    step: uint32 = 0
    data: sequence[uint8] = b""  # bytes on the fast path, see below


def _use_bytes_for(cls: type[IdlStruct], *fields: str) -> None:
    """Serialise `sequence<uint8>` members from/to `bytes` in one copy.

    The type object (XTypes) still says `sequence<uint8>`; only the Python (de)serialiser of the member is
    swapped for Cyclone's `BytesMachine`, whose wire format (uint32 length + raw bytes) is the same.
    """
    idl = cls.__idl__
    idl.populate()
    for machine in (idl.v1_machine, idl.v2_machine):
        assert isinstance(machine, StructMachine), type(machine)
        for name in fields:
            machine.members_machines[name] = BytesMachine()


_use_bytes_for(Image, "data")


@dataclass
class JointState(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
    header: Header = field(default_factory=Header)
    name: sequence[str] = field(default_factory=list)
    position: sequence[float64] = field(default_factory=list)
    velocity: sequence[float64] = field(default_factory=list)
    effort: sequence[float64] = field(default_factory=list)


@dataclass
class JointTrajectoryPoint(IdlStruct, typename="trajectory_msgs::msg::dds_::JointTrajectoryPoint_"):
    positions: sequence[float64] = field(default_factory=list)
    velocities: sequence[float64] = field(default_factory=list)
    accelerations: sequence[float64] = field(default_factory=list)
    effort: sequence[float64] = field(default_factory=list)
    time_from_start: Duration = field(default_factory=Duration)


@dataclass
class JointTrajectory(IdlStruct, typename="trajectory_msgs::msg::dds_::JointTrajectory_"):
    header: Header = field(default_factory=Header)
    joint_names: sequence[str] = field(default_factory=list)
    points: sequence[JointTrajectoryPoint] = field(default_factory=list)


@dataclass
class Clock(IdlStruct, typename="rosgraph_msgs::msg::dds_::Clock_"):
    clock: Time = field(default_factory=Time)


# --- std_srvs/Trigger over rmw_cyclonedds ------------------------------------------------------
# rmw_cyclonedds prefixes every request and reply with a 16-byte header
# (`cdds_request_header_t { uint64_t guid; int64_t seq; }`): the client's id and the request's
# sequence number, echoed unchanged by the server.  ros2-client's "Cyclone" service mapping reads the
# same 16 bytes as ([u8; 8], i32, u32) and echoes them back, so both agree on the wire.  Since CDR puts
# no padding around a nested struct, the header is flattened into the payload struct; the DDS type
# name stays the ROS one.


@dataclass
class TriggerRequestWire(IdlStruct, typename="std_srvs::srv::dds_::Trigger_Request_"):
    client_guid: uint64 = 0
    sequence_number: int64 = 0
    structure_needs_at_least_one_member: uint8 = 0


@dataclass
class TriggerResponseWire(IdlStruct, typename="std_srvs::srv::dds_::Trigger_Response_"):
    client_guid: uint64 = 0
    sequence_number: int64 = 0
    success: bool = False
    message: str = ""


def time_from_ns(ns: int) -> Time:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nsec)


def time_to_ns(stamp: Time | Duration) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def duration_from_ns(ns: int) -> Duration:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return Duration(sec=sec, nanosec=nsec)
