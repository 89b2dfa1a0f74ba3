"""Transport-neutral message data and the Transport interface.

The bridge only talks to a `Transport`; two implementations exist: `CycloneTransport` (plain Cyclone DDS
speaking ROS 2 topics/types, usable without a ROS installation) and `RclpyTransport` (rclpy, for a ROS 2
Jazzy machine).
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, Literal, TypeVar, overload

import numpy as np

from ..arrays import FloatArray, ImageArray, IntArray


@dataclass
class ImageData:
    stamp_ns: int
    frame_id: str
    image: ImageArray  # (H, W, 3) uint8 for rgb8
    encoding: str = "rgb8"


@dataclass
class JointStateData:
    stamp_ns: int
    names: list[str]
    position: FloatArray
    velocity: FloatArray = field(default_factory=lambda: np.zeros(0))
    effort: FloatArray = field(default_factory=lambda: np.zeros(0))
    frame_id: str = ""


@dataclass
class TrajectoryData:
    """A JointTrajectory: `positions[i]` is due at `stamp_ns + times_from_start_ns[i]`."""

    stamp_ns: int
    joint_names: list[str]
    positions: FloatArray  # (T, D) float64; ragged input is padded with NaN
    times_from_start_ns: IntArray  # (T,) int64
    frame_id: str = ""
    ragged: bool = False  # True when the points did not all have len(joint_names) positions

    def point_times_ns(self) -> IntArray:
        return self.stamp_ns + self.times_from_start_ns.astype(np.int64)


@dataclass
class TriggerResult:
    success: bool
    message: str


@dataclass(frozen=True)
class QosSpec:
    reliable: bool = True
    depth: int = 10  # keep-last depth

    def __post_init__(self) -> None:
        if self.depth < 1:
            raise ValueError(f"depth must be at least 1, not {self.depth}")


SENSOR_QOS = QosSpec(reliable=False, depth=5)
DEFAULT_QOS = QosSpec(reliable=True, depth=10)

MSG_KINDS = ("image", "joint_state", "trajectory", "clock")


class Publisher(abc.ABC):
    @abc.abstractmethod
    def publish(self, msg: ImageData | JointStateData | TrajectoryData | int) -> None:
        """Publish one message (`int` = clock stamp in ns for the `clock` kind)."""

    @abc.abstractmethod
    def matched_count(self) -> int:
        """Number of matched remote readers."""


M = TypeVar("M")  # the neutral message type of a subscription


class Subscription(abc.ABC, Generic[M]):
    @abc.abstractmethod
    def take(self) -> list[M]:
        """All messages received since the last call (neutral dataclasses), oldest first."""

    @abc.abstractmethod
    def matched_count(self) -> int:
        """Number of matched remote writers."""


class TriggerClient(abc.ABC):
    @abc.abstractmethod
    def wait_for_service(self, timeout_s: float) -> bool:
        """True once a server is matched."""

    @abc.abstractmethod
    def call(self, timeout_s: float) -> TriggerResult | None:
        """Send a request and wait for its reply; None on timeout."""


class TriggerServer(abc.ABC):
    @abc.abstractmethod
    def spin_once(self, timeout_s: float = 0.0) -> int:
        """Answer pending requests; returns how many were answered."""


class Transport(abc.ABC):
    """What the bridge needs from a middleware."""

    name: str = "abstract"

    @abc.abstractmethod
    def publisher(self, topic: str, kind: str, qos: QosSpec = DEFAULT_QOS) -> Publisher: ...

    @overload
    def subscription(self, topic: str, kind: Literal["image"], qos: QosSpec = ...) -> Subscription[ImageData]: ...
    @overload
    def subscription(
        self, topic: str, kind: Literal["joint_state"], qos: QosSpec = ...
    ) -> Subscription[JointStateData]: ...
    @overload
    def subscription(
        self, topic: str, kind: Literal["trajectory"], qos: QosSpec = ...
    ) -> Subscription[TrajectoryData]: ...
    @overload
    def subscription(self, topic: str, kind: Literal["clock"], qos: QosSpec = ...) -> Subscription[int]: ...
    @overload
    def subscription(self, topic: str, kind: str, qos: QosSpec = ...) -> Subscription[Any]: ...
    @abc.abstractmethod
    def subscription(self, topic: str, kind: str, qos: QosSpec = DEFAULT_QOS) -> Subscription[Any]:
        """Messages of `kind` (image, joint_state, trajectory, clock) as neutral dataclasses (clock: ns)."""

    @abc.abstractmethod
    def trigger_client(self, service: str) -> TriggerClient: ...

    @abc.abstractmethod
    def trigger_server(self, service: str, handler: Callable[[], TriggerResult]) -> TriggerServer: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def ros_topic_name(name: str) -> str:
    """Normalise a ROS name to an absolute one without a trailing slash (`image` -> `/image`)."""
    name = name.strip()
    if not name.startswith("/"):
        name = "/" + name
    return name.rstrip("/") or "/"
