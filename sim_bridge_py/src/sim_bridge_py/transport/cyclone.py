"""Cyclone DDS transport speaking ROS 2 topics and types (no ROS installation needed).

ROS 2 conventions implemented here:
* topic `/a/b` is DDS topic `rt/a/b`; service `/s` uses `rq/sRequest` and `rr/sReply`;
* types are named `pkg::msg::dds_::Type_` (see `msgs.py`), plain CDR, XCDR1 only;
* services carry rmw_cyclonedds' 16-byte request header (client id, sequence number).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from cyclonedds.core import Policy, Qos
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from .. import msgs
from .base import (
    DEFAULT_QOS,
    ImageData,
    JointStateData,
    Publisher,
    QosSpec,
    Subscription,
    TrajectoryData,
    Transport,
    TriggerClient,
    TriggerResult,
    TriggerServer,
    ros_topic_name,
)

log = logging.getLogger(__name__)

LOOPBACK_CONFIG = """<CycloneDDS><Domain Id="any">
  <General>
    <Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces>
    <AllowMulticast>false</AllowMulticast>
  </General>
  <Discovery>
    <ParticipantIndex>auto</ParticipantIndex>
    <MaxAutoParticipantIndex>{max_index}</MaxAutoParticipantIndex>
    <Peers><Peer address="127.0.0.1"/></Peers>
    <LeaseDuration>60 s</LeaseDuration>
  </Discovery>
</Domain></CycloneDDS>"""


def loopback_config(max_participant_index: int = 32) -> str:
    """Cyclone XML for loopback-only, unicast-only discovery (lo has no multicast here).

    The lease is 60 s (Cyclone's default is 10 s; RustDDS, the node's DDS, announces 50 s):
    with a 10 s lease a few lost participant announcements (a lossy network) made the node drop
    the bridge, and the two never matched again (tests/test_lossy_network.py).
    """
    return LOOPBACK_CONFIG.format(max_index=max_participant_index)


def ros_domain_id(default: int = 0) -> int:
    value = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not value:
        return default
    domain = int(value)
    if not 0 <= domain <= 232:
        raise ValueError(f"ROS_DOMAIN_ID={domain} outside [0, 232]")
    return domain


_TYPES: dict[str, type] = {
    "image": msgs.Image,
    "joint_state": msgs.JointState,
    "trajectory": msgs.JointTrajectory,
    "clock": msgs.Clock,
}


def _qos(spec: QosSpec) -> Qos:
    reliability = (
        Policy.Reliability.Reliable(duration(seconds=1)) if spec.reliable else Policy.Reliability.BestEffort
    )
    return Qos(
        reliability,
        Policy.History.KeepLast(spec.depth),
        Policy.Durability.Volatile,
        # XCDR1 only: rustdds does not speak XCDR2.
        Policy.DataRepresentation(use_cdrv0_representation=True),
    )


# ---- neutral <-> wire conversion ---------------------------------------------------------------


def to_wire(kind: str, msg: Any) -> Any:
    if kind == "image":
        assert isinstance(msg, ImageData)
        img = np.ascontiguousarray(msg.image, dtype=np.uint8)
        if img.ndim == 2:
            img = img[:, :, None]
        h, w, c = img.shape
        return msgs.Image(
            header=msgs.Header(stamp=msgs.time_from_ns(msg.stamp_ns), frame_id=msg.frame_id),
            height=h,
            width=w,
            encoding=msg.encoding,
            is_bigendian=0,
            step=w * c,
            data=img.tobytes(),
        )
    if kind == "joint_state":
        assert isinstance(msg, JointStateData)
        return msgs.JointState(
            header=msgs.Header(stamp=msgs.time_from_ns(msg.stamp_ns), frame_id=msg.frame_id),
            name=list(msg.names),
            position=[float(x) for x in np.asarray(msg.position).ravel()],
            velocity=[float(x) for x in np.asarray(msg.velocity).ravel()],
            effort=[float(x) for x in np.asarray(msg.effort).ravel()],
        )
    if kind == "trajectory":
        assert isinstance(msg, TrajectoryData)
        points = [
            msgs.JointTrajectoryPoint(
                positions=[float(x) for x in row if not np.isnan(x)] if msg.ragged else [float(x) for x in row],
                time_from_start=msgs.duration_from_ns(int(t)),
            )
            for row, t in zip(np.asarray(msg.positions), np.asarray(msg.times_from_start_ns), strict=False)
        ]
        return msgs.JointTrajectory(
            header=msgs.Header(stamp=msgs.time_from_ns(msg.stamp_ns), frame_id=msg.frame_id),
            joint_names=list(msg.joint_names),
            points=points,
        )
    if kind == "clock":
        return msgs.Clock(clock=msgs.time_from_ns(int(msg)))
    raise ValueError(f"unknown message kind {kind!r}")


def from_wire(kind: str, wire: Any) -> Any:
    if kind == "image":
        channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}.get(wire.encoding)
        data = np.frombuffer(bytes(wire.data), dtype=np.uint8)
        if channels is not None and wire.height * wire.width * channels == data.size:
            image = data.reshape(wire.height, wire.width, channels)
        else:
            image = data.copy()
        return ImageData(
            stamp_ns=msgs.time_to_ns(wire.header.stamp),
            frame_id=wire.header.frame_id,
            image=image,
            encoding=wire.encoding,
        )
    if kind == "joint_state":
        return JointStateData(
            stamp_ns=msgs.time_to_ns(wire.header.stamp),
            names=list(wire.name),
            position=np.asarray(wire.position, dtype=np.float64),
            velocity=np.asarray(wire.velocity, dtype=np.float64),
            effort=np.asarray(wire.effort, dtype=np.float64),
            frame_id=wire.header.frame_id,
        )
    if kind == "trajectory":
        return trajectory_from_lists(
            stamp_ns=msgs.time_to_ns(wire.header.stamp),
            joint_names=list(wire.joint_names),
            point_positions=[list(p.positions) for p in wire.points],
            times_ns=[msgs.time_to_ns(p.time_from_start) for p in wire.points],
            frame_id=wire.header.frame_id,
        )
    if kind == "clock":
        return msgs.time_to_ns(wire.clock)
    raise ValueError(f"unknown message kind {kind!r}")


def trajectory_from_lists(
    stamp_ns: int,
    joint_names: list[str],
    point_positions: list[list[float]],
    times_ns: list[int],
    frame_id: str = "",
) -> TrajectoryData:
    width = max([len(joint_names)] + [len(p) for p in point_positions])
    arr = np.full((len(point_positions), width), np.nan, dtype=np.float64)
    ragged = False
    for i, p in enumerate(point_positions):
        arr[i, : len(p)] = p
        ragged |= len(p) != len(joint_names)
    return TrajectoryData(
        stamp_ns=stamp_ns,
        joint_names=joint_names,
        positions=arr,
        times_from_start_ns=np.asarray(times_ns, dtype=np.int64),
        frame_id=frame_id,
        ragged=ragged,
    )


# ---- endpoints ---------------------------------------------------------------------------------


class _CyclonePublisher(Publisher):
    def __init__(self, writer: DataWriter[Any], kind: str) -> None:
        self._writer = writer
        self._kind = kind

    def publish(self, msg: Any) -> None:
        self._writer.write(to_wire(self._kind, msg))

    def matched_count(self) -> int:
        return len(self._writer.get_matched_subscriptions())


class _CycloneSubscription(Subscription[Any]):
    def __init__(self, reader: DataReader[Any], kind: str) -> None:
        self._reader = reader
        self._kind = kind
        self._type = _TYPES[kind]

    def take(self) -> list[Any]:
        out = []
        while True:
            samples = self._reader.take(N=64)
            if not samples:
                break
            for s in samples:
                if isinstance(s, self._type):
                    out.append(from_wire(self._kind, s))
        return out

    def matched_count(self) -> int:
        return len(self._reader.get_matched_publications())


def _service_topics(service: str) -> tuple[str, str]:
    name = ros_topic_name(service)
    return f"rq{name}Request", f"rr{name}Reply"


class _CycloneTriggerClient(TriggerClient):
    def __init__(self, dp: DomainParticipant, service: str) -> None:
        rq, rr = _service_topics(service)
        qos = _qos(DEFAULT_QOS)
        self._writer = DataWriter(dp, Topic(dp, rq, msgs.TriggerRequestWire), qos=qos)
        self._reader = DataReader(dp, Topic(dp, rr, msgs.TriggerResponseWire), qos=qos)
        # rmw_cyclonedds uses any 64-bit client id and the server echoes it; ros2-client's Cyclone
        # mapping echoes the last 8 bytes of the request writer's GUID instead: use those so both agree.
        self._guid = int.from_bytes(self._writer.guid.bytes[8:16], "little")
        self._seq = 0

    def wait_for_service(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while True:
            if self._writer.get_matched_subscriptions() and self._reader.get_matched_publications():
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)

    def call(self, timeout_s: float) -> TriggerResult | None:
        deadline = time.monotonic() + timeout_s
        if not self.wait_for_service(timeout_s):
            return None
        self._reader.take(N=64)  # drop stale replies
        self._seq += 1
        seq = self._seq
        request = msgs.TriggerRequestWire(client_guid=self._guid, sequence_number=seq)
        # Matching seen from this side does not mean the server has matched our reply reader
        # yet (discovery is asymmetric, durability volatile): a request answered before then is
        # lost, so resend the same request (same sequence number) until the reply arrives.
        next_send = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_send:
                self._writer.write(request)
                next_send = time.monotonic() + _RESEND_S
            for s in self._reader.take(N=16):
                if not isinstance(s, msgs.TriggerResponseWire):
                    continue
                if s.sequence_number == seq and s.client_guid == self._guid:
                    return TriggerResult(success=bool(s.success), message=str(s.message))
            time.sleep(0.005)
        return None


_RESEND_S = 0.5
"""Seconds between resends of an unanswered service request."""


class _CycloneTriggerServer(TriggerServer):
    def __init__(self, dp: DomainParticipant, service: str, handler: Callable[[], TriggerResult]) -> None:
        rq, rr = _service_topics(service)
        qos = _qos(DEFAULT_QOS)
        self._reader = DataReader(dp, Topic(dp, rq, msgs.TriggerRequestWire), qos=qos)
        self._writer = DataWriter(dp, Topic(dp, rr, msgs.TriggerResponseWire), qos=qos)
        self._handler = handler

    def spin_once(self, timeout_s: float = 0.0) -> int:
        deadline = time.monotonic() + timeout_s
        answered = 0
        while True:
            for s in self._reader.take(N=16):
                if not isinstance(s, msgs.TriggerRequestWire):
                    continue
                result = self._handler()
                self._writer.write(
                    msgs.TriggerResponseWire(
                        client_guid=s.client_guid,
                        sequence_number=s.sequence_number,
                        success=result.success,
                        message=result.message,
                    )
                )
                answered += 1
            if answered or time.monotonic() >= deadline:
                return answered
            time.sleep(0.005)


class CycloneTransport(Transport):
    """ROS 2-compatible pub/sub and std_srvs/Trigger over the `cyclonedds` Python wheel."""

    name = "cyclonedds"

    def __init__(self, domain_id: int | None = None, loopback: bool | None = None) -> None:
        self.domain_id = ros_domain_id() if domain_id is None else domain_id
        # An explicit CYCLONEDDS_URI wins; otherwise default to loopback-only unicast discovery.
        if loopback is None:
            loopback = not os.environ.get("CYCLONEDDS_URI")
        self._domain = Domain(self.domain_id, loopback_config()) if loopback else None
        self._dp = DomainParticipant(self.domain_id)
        self._topics: dict[str, Topic[Any]] = {}
        self._lock = threading.Lock()
        self._entities: list[Any] = []

    def _topic(self, topic: str, kind: str) -> Topic[Any]:
        dds_name = "rt" + ros_topic_name(topic)
        with self._lock:
            if dds_name not in self._topics:
                self._topics[dds_name] = Topic(self._dp, dds_name, _TYPES[kind])
            return self._topics[dds_name]

    def publisher(self, topic: str, kind: str, qos: QosSpec = DEFAULT_QOS) -> Publisher:
        writer = DataWriter(self._dp, self._topic(topic, kind), qos=_qos(qos))
        self._entities.append(writer)
        return _CyclonePublisher(writer, kind)

    def subscription(self, topic: str, kind: str, qos: QosSpec = DEFAULT_QOS) -> Subscription[Any]:
        reader = DataReader(self._dp, self._topic(topic, kind), qos=_qos(qos))
        self._entities.append(reader)
        return _CycloneSubscription(reader, kind)

    def trigger_client(self, service: str) -> TriggerClient:
        return _CycloneTriggerClient(self._dp, service)

    def trigger_server(self, service: str, handler: Callable[[], TriggerResult]) -> TriggerServer:
        return _CycloneTriggerServer(self._dp, service, handler)

    def close(self) -> None:
        # Cyclone entities are released with the participant when the Python objects go away.
        self._entities.clear()
        self._topics.clear()
