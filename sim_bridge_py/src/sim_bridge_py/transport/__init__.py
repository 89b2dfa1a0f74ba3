"""Transports: rclpy when importable, otherwise Cyclone DDS speaking the same ROS 2 topics/types."""

from __future__ import annotations

import logging

from .base import (
    DEFAULT_QOS,
    SENSOR_QOS,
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
)

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_QOS",
    "SENSOR_QOS",
    "ImageData",
    "JointStateData",
    "Publisher",
    "QosSpec",
    "Subscription",
    "TrajectoryData",
    "Transport",
    "TriggerClient",
    "TriggerResult",
    "TriggerServer",
    "make_transport",
]


def make_transport(kind: str = "auto", domain_id: int | None = None) -> Transport:
    """`auto`: rclpy when importable, else Cyclone DDS. `cyclone` / `rclpy` force one."""
    if kind in ("auto", "rclpy"):
        from .ros import RclpyTransport, rclpy_available

        if rclpy_available():
            if domain_id is not None:
                log.warning("rclpy transport: the domain comes from ROS_DOMAIN_ID, ignoring domain_id")
            return RclpyTransport()
        if kind == "rclpy":
            raise RuntimeError("rclpy transport requested but rclpy / ROS 2 message packages are not importable")
    if kind in ("auto", "cyclone"):
        from .cyclone import CycloneTransport

        return CycloneTransport(domain_id=domain_id)
    raise ValueError(f"unknown transport {kind!r} (auto, cyclone, rclpy)")
