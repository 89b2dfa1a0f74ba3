"""rclpy transport for a ROS 2 (Jazzy) machine.

Not exercised on the development machine (no ROS there): it is written against the public rclpy API
and only imported when `rclpy` is importable.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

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
)


def rclpy_available() -> bool:
    try:
        import rclpy  # noqa: F401
        from sensor_msgs.msg import Image  # noqa: F401
    except ImportError:
        return False
    return True


def _split_ns(ns: int) -> tuple[int, int]:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return sec, nsec


class RclpyTransport(Transport):
    name = "rclpy"

    def __init__(self, node_name: str = "sim_bridge") -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self._rclpy = rclpy
        if not rclpy.ok():
            rclpy.init()
        self._node = rclpy.create_node(node_name)
        self._executor = SingleThreadedExecutor()
        self._executor.add_node(self._node)
        self._stop = False
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop and self._rclpy.ok():
            self._executor.spin_once(timeout_sec=0.05)

    @staticmethod
    def _qos(spec: QosSpec) -> Any:
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

        return QoSProfile(
            depth=spec.depth,
            history=HistoryPolicy.KEEP_LAST,
            reliability=ReliabilityPolicy.RELIABLE if spec.reliable else ReliabilityPolicy.BEST_EFFORT,
        )

    @staticmethod
    def _msg_type(kind: str) -> Any:
        if kind == "image":
            from sensor_msgs.msg import Image

            return Image
        if kind == "joint_state":
            from sensor_msgs.msg import JointState

            return JointState
        if kind == "trajectory":
            from trajectory_msgs.msg import JointTrajectory

            return JointTrajectory
        if kind == "clock":
            from rosgraph_msgs.msg import Clock

            return Clock
        raise ValueError(kind)

    def publisher(self, topic: str, kind: str, qos: QosSpec = DEFAULT_QOS) -> Publisher:
        pub = self._node.create_publisher(self._msg_type(kind), topic, self._qos(qos))
        return _RosPublisher(pub, kind, self._msg_type(kind))

    def subscription(self, topic: str, kind: str, qos: QosSpec = DEFAULT_QOS) -> Subscription[Any]:
        sub = _RosSubscription(kind)
        sub.handle = self._node.create_subscription(self._msg_type(kind), topic, sub.callback, self._qos(qos))
        return sub

    def trigger_client(self, service: str) -> TriggerClient:
        from std_srvs.srv import Trigger

        return _RosTriggerClient(self._node.create_client(Trigger, service))

    def trigger_server(self, service: str, handler: Callable[[], TriggerResult]) -> TriggerServer:
        from std_srvs.srv import Trigger

        def cb(_req: Any, resp: Any) -> Any:
            r = handler()
            resp.success, resp.message = r.success, r.message
            return resp

        srv = _RosTriggerServer()
        srv.handle = self._node.create_service(Trigger, service, cb)
        return srv

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=1.0)
        self._executor.remove_node(self._node)
        self._node.destroy_node()


class _RosPublisher(Publisher):
    def __init__(self, pub: Any, kind: str, msg_type: Any) -> None:
        self._pub, self._kind, self._type = pub, kind, msg_type

    def publish(self, msg: Any) -> None:
        m = self._type()
        if self._kind == "clock":
            m.clock.sec, m.clock.nanosec = _split_ns(int(msg))
        elif self._kind == "image":
            assert isinstance(msg, ImageData)
            img = np.ascontiguousarray(msg.image, dtype=np.uint8)
            m.header.stamp.sec, m.header.stamp.nanosec = _split_ns(msg.stamp_ns)
            m.header.frame_id = msg.frame_id
            m.height, m.width = img.shape[0], img.shape[1]
            m.encoding = msg.encoding
            m.step = img.shape[1] * (img.shape[2] if img.ndim == 3 else 1)
            m.data = img.tobytes()
        elif self._kind == "joint_state":
            assert isinstance(msg, JointStateData)
            m.header.stamp.sec, m.header.stamp.nanosec = _split_ns(msg.stamp_ns)
            m.name = list(msg.names)
            m.position = [float(x) for x in msg.position]
            m.velocity = [float(x) for x in msg.velocity]
            m.effort = [float(x) for x in msg.effort]
        elif self._kind == "trajectory":
            from trajectory_msgs.msg import JointTrajectoryPoint

            assert isinstance(msg, TrajectoryData)
            m.header.stamp.sec, m.header.stamp.nanosec = _split_ns(msg.stamp_ns)
            m.joint_names = list(msg.joint_names)
            for row, t in zip(msg.positions, msg.times_from_start_ns, strict=False):
                p = JointTrajectoryPoint()
                p.positions = [float(x) for x in row if not np.isnan(x)]
                p.time_from_start.sec, p.time_from_start.nanosec = _split_ns(int(t))
                m.points.append(p)
        self._pub.publish(m)

    def matched_count(self) -> int:
        return int(self._pub.get_subscription_count())


class _RosSubscription(Subscription[Any]):
    def __init__(self, kind: str) -> None:
        self._kind = kind
        self._lock = threading.Lock()
        self._queue: list[Any] = []
        self.handle: Any = None

    def callback(self, m: Any) -> None:
        from .cyclone import trajectory_from_lists

        def ns(t: Any) -> int:
            return int(t.sec) * 1_000_000_000 + int(t.nanosec)

        if self._kind == "trajectory":
            item: Any = trajectory_from_lists(
                ns(m.header.stamp),
                list(m.joint_names),
                [list(p.positions) for p in m.points],
                [ns(p.time_from_start) for p in m.points],
            )
        elif self._kind == "joint_state":
            item = JointStateData(ns(m.header.stamp), list(m.name), np.asarray(m.position, dtype=np.float64))
        elif self._kind == "image":
            data = np.frombuffer(bytes(m.data), dtype=np.uint8)
            item = ImageData(ns(m.header.stamp), m.header.frame_id, data.reshape(m.height, m.width, -1), m.encoding)
        else:
            item = ns(m.clock)
        with self._lock:
            self._queue.append(item)

    def take(self) -> list[Any]:
        with self._lock:
            out, self._queue = self._queue, []
        return out

    def matched_count(self) -> int:
        return int(self.handle.get_publisher_count()) if self.handle is not None else 0


class _RosTriggerClient(TriggerClient):
    def __init__(self, client: Any) -> None:
        self._client = client

    def wait_for_service(self, timeout_s: float) -> bool:
        return bool(self._client.wait_for_service(timeout_sec=timeout_s))

    def call(self, timeout_s: float) -> TriggerResult | None:
        from std_srvs.srv import Trigger

        if not self.wait_for_service(timeout_s):
            return None
        future = self._client.call_async(Trigger.Request())
        deadline = time.monotonic() + timeout_s
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.005)
        if not future.done():
            return None
        r = future.result()
        return TriggerResult(bool(r.success), str(r.message))


class _RosTriggerServer(TriggerServer):
    handle: Any = None

    def spin_once(self, timeout_s: float = 0.0) -> int:
        time.sleep(timeout_s)  # the executor thread answers requests
        return 0
