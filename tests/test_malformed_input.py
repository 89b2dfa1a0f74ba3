"""Malformed bytes (issue 14): a peer publishes garbage under the node's exact DDS topic and type
names, for every topic the node subscribes to, and the node must shrug it off.

The node (`$MTDP_NODE_BIN`, default the release build) runs the shipped image policy
(`config/pusht_image_mtdp_i.yaml`: camera `/top/image_raw` 64x64 rgb8 + proprio `/joint_states`
with joints agent_x, agent_y) in a DDS domain of its own on loopback. A "malicious" participant
in this process then sends a few hundred payloads per topic, interleaved: random bytes, real
messages truncated at random points, real messages whose length fields claim gigabytes
(frame_id / encoding / name strings, the data / name / position sequences, height / width /
step), encapsulation ids RustDDS does not decode (XCDR2 ones, undefined ones, junk) and
PL_CDR_LE, big-endian bodies, strings that are not UTF-8 or lack their NUL, unknown image
encodings, images whose data does not fit their size, JointStates with NaN / inf, wrong names
or wrong lengths, other message types under the right type name ("type name right, layout
wrong"), a few large (256 KiB, fragmented) payloads and a final unpaced burst. Then it publishes
good input (the bridge's own Cyclone transport) and the node must answer with chunks.
Well-formed images of another size or encoding (96x96, bgr8, mono8, ...) are not garbage: the
node resamples and reorders them, so none is sent.

Asserted: the node stays alive and exits cleanly on SIGINT; its RSS stays bounded; no chunk is
published and no sample is accepted (`obs_age_s[...]` stays `never`, `chunks_published` 0) while
only garbage comes in; `/diagnostics` counts the payloads that decoded but were invalid under
`rejected[<topic>]`, names the last reason under `last_rejection[<topic>]` and reports ERROR;
the payloads that cannot be decoded at all are seen by the node (its log); after the garbage,
good input gives chunks within `GOOD_INPUT_CHUNK_TIMEOUT_S` and is not rejected.

How arbitrary bytes get on the wire: Cyclone's Python `DataWriter.write` serialises the sample
(`IdlStruct.serialize`: the 4-byte encapsulation header, then the CDR body) and hands those bytes
to `_clayer.ddspy_write`, which checks them against the writer's type (for the real Image type a
truncated message or an overlong length is refused with DDS_RETCODE_BAD_PARAMETER) and sends them
as the RTPS serialized payload. The writers here use a type of the node's type name whose only
member is one `uint8` (`_RawImage`, `_RawJointState`): any payload of at least 5 bytes (header + 1)
passes that check and is sent verbatim, header included, except that Cyclone sets the low bit of
the representation id (byte 1, the little-endian flag: 00 00 CDR_BE goes out as 00 01 CDR_LE,
00 02 PL_CDR_BE as 00 03 PL_CDR_LE). Every payload here is built in its wire form (that bit
set), so the node's RustDDS reader gets exactly the bytes built here (checked locally by
`test_raw_writer_sends_the_payload_verbatim`; the node logs a decode failure per undecodable
payload), plus the zero padding to a multiple of 4 bytes that an RTPS DATA submessage carries
(RustDDS hands the padding to the decoder as part of the payload). A big-endian encapsulation
cannot be sent this way; a big-endian body under a little-endian header can (and is). RustDDS
matches writers by topic and type name only, so these writers match the node's readers; Cyclone
keeps them apart from the real-typed writers of the good phase (different type objects).
"""

# (no `from __future__ import annotations`: cyclonedds cannot resolve the IDL structs' string annotations)
import math
import os
import random
import re
import signal
import struct
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from cyclonedds._clayer import ddspy_take, ddspy_write
from cyclonedds.core import InstanceState, Policy, Qos, SampleState, ViewState
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import sequence, uint8
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration
from sim_bridge_py.transport.base import (
    ImageData,
    JointStateData,
    Publisher,
    QosSpec,
    Subscription,
    TrajectoryData,
)
from sim_bridge_py.transport.cyclone import CycloneTransport, loopback_config

from sim_bridge_py import msgs

REPO = Path(__file__).resolve().parents[1]
NODE = Path(os.environ.get("MTDP_NODE_BIN", REPO / "target" / "release" / "mtdp_node"))
PARAMS = "config/pusht_image_mtdp_i.yaml"
# what config/pusht_image_mtdp_i.yaml and config/sim/pusht_64.yaml name
IMAGE_TOPIC = "/top/image_raw"
PROPRIO_TOPIC = "/joint_states"
CHUNK_TOPIC = "/mtdp_node/action_chunk"  # action_topic ~/action_chunk of node /mtdp_node
DIAG_TOPIC = "/diagnostics"
JOINTS = ["agent_x", "agent_y"]
ACTION_JOINTS = ["action_x", "action_y"]
HEIGHT = WIDTH = 64
SEED = 14  # issue 14

# Decode failures (payloads RustDDS cannot deserialize as the node's type) are counted per source
# with the conversion failures (`spawn_subscription` / `count_bad` in mtdp_node/src/ros/node.rs:
# `rejected[<topic>]`, `rejected_total`, `last_rejection[<topic>]`). False restores the check for
# a node that only logs them.
DECODE_ERRORS_COUNTED = True

# Fraction of the paced, deterministic payloads the node must be seen to handle (the camera
# subscription is best effort, keep last 2: a datagram may get lost on a loaded host).
MIN_SEEN_FRACTION = 0.9
# Seconds between two garbage sends (the topics alternate, so each topic gets one every 2 x
# this): slower than the 10 ms the node's subscription thread sleeps after each decode failure,
# so its keep-last-2 camera queue does not overflow and the counts stay exact.
SEND_GAP_S = 0.012
BURST_PER_TOPIC = 100
LARGE_PER_TOPIC = 4
LARGE_BYTES = 256 * 1024
# The node's RSS may grow by at most this while only garbage comes in. Every payload is at most
# LARGE_BYTES and all of them together are about 6 MiB (the test checks < 8), each reader keeps only
# its last 2 (camera) or 10 (proprio) samples, and decoding allocates no more than the payload
# holds (cdr-encoding checks a claimed length against the bytes left before reading; serde grows
# a Vec element by element, at most ~6x the payload for Vec<String> of empty strings). So a few
# MiB are expected; 64 MiB leaves room for allocator arenas and DDS buffers, while honouring any
# one of the claimed lengths (0x7fffffff bytes, 0x7fffffff f64 positions, 2^32 strings, a
# 2^31-row image) would need gigabytes.
RSS_GROWTH_LIMIT_MIB = 64
GOOD_INPUT_CHUNK_TIMEOUT_S = 10.0
STAMP_NS = 1_700_000_000_123_456_789  # stamp of the garbage (content never matters)

# Expected handling of each payload kind by the node (rustdds 0.15.1, cdr-encoding 0.11):
DECODE = "decode"  # RustDDS cannot deserialize it: a decode failure (not counted yet)
CONTENT = "content"  # decodes, then the node's check rejects it: counted in rejected[...]
EITHER = "either"  # one of the two (random bytes, other types' layouts, unpaced burst)


def _domain_id() -> int:
    # 20..99: apart from test_node_bridge_e2e.py (150..229) and sim_bridge_py/tests (101..220)
    return 20 + (os.getpid() * 11) % 80


# ---- DDS types ---------------------------------------------------------------------------------


@dataclass
class _RawImage(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    """The node's Image type name with a one-byte layout: carries any payload of >= 5 bytes."""

    first: uint8 = 0


@dataclass
class _RawJointState(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
    first: uint8 = 0


@dataclass
class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    key: str = ""
    value: str = ""


@dataclass
class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    level: uint8 = 0
    name: str = ""
    message: str = ""
    hardware_id: str = ""
    values: sequence[KeyValue] = field(default_factory=list)


@dataclass
class DiagnosticArray(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
    header: msgs.Header = field(default_factory=msgs.Header)
    status: sequence[DiagnosticStatus] = field(default_factory=list)


DIAG_ERROR = 2


def _qos(reliable: bool, depth: int) -> Qos:
    return Qos(
        Policy.Reliability.Reliable(duration(seconds=1)) if reliable else Policy.Reliability.BestEffort,
        Policy.History.KeepLast(depth),
        Policy.Durability.Volatile,
        Policy.DataRepresentation(use_cdrv0_representation=True),  # XCDR1: what RustDDS speaks
    )


def _on_wire(payload: bytes) -> bytes:
    """What Cyclone sends for `payload`: the same bytes, the little-endian bit of byte 1 set."""
    return payload[:1] + bytes([payload[1] | 1]) + payload[2:]


def _raw_write(writer: DataWriter, payload: bytes) -> None:
    """Sends `payload` (encapsulation header + CDR body) as the serialized sample."""
    assert len(payload) >= 5, "a one-uint8 type needs the 4-byte header and one byte"
    rc = ddspy_write(writer._ref, payload)
    assert rc == 0, f"ddspy_write refused {len(payload)} bytes: {rc}"


# ---- CDR (XCDR1) -------------------------------------------------------------------------------

CDR_LE = b"\x00\x01\x00\x00"


class Cdr:
    """A CDR body writer (alignment counted from the body's start, as after the 4-byte header).

    The `length=` arguments override what a length field claims, whatever follows."""

    def __init__(self, big_endian: bool = False) -> None:
        self.buf = bytearray()
        self.e = ">" if big_endian else "<"

    def _align(self, n: int) -> None:
        self.buf += b"\0" * (-len(self.buf) % n)

    def u8(self, v: int) -> "Cdr":
        self.buf += struct.pack("B", v)
        return self

    def u32(self, v: int) -> "Cdr":
        self._align(4)
        self.buf += struct.pack(self.e + "I", v & 0xFFFFFFFF)
        return self

    def i32(self, v: int) -> "Cdr":
        self._align(4)
        self.buf += struct.pack(self.e + "i", v)
        return self

    def f64(self, v: float) -> "Cdr":
        self._align(8)
        self.buf += struct.pack(self.e + "d", v)
        return self

    def string(self, s: bytes, length: int | None = None, nul: bool = True) -> "Cdr":
        body = s + (b"\0" if nul else b"")
        return self.u32(len(body) if length is None else length)._raw(body)

    def octets(self, data: bytes, length: int | None = None) -> "Cdr":
        return self.u32(len(data) if length is None else length)._raw(data)

    def f64s(self, values: list[float], length: int | None = None) -> "Cdr":
        self.u32(len(values) if length is None else length)
        for v in values:
            self.f64(v)
        return self

    def _raw(self, b: bytes) -> "Cdr":
        self.buf += b
        return self

    def body(self) -> bytes:
        return bytes(self.buf)


def image_body(
    data: bytes,
    *,
    height: int = HEIGHT,
    width: int = WIDTH,
    encoding: bytes = b"rgb8",
    step: int | None = None,
    frame_id: bytes = b"top",
    frame_id_len: int | None = None,
    encoding_len: int | None = None,
    encoding_nul: bool = True,
    data_len: int | None = None,
    big_endian: bool = False,
) -> bytes:
    sec, nsec = divmod(STAMP_NS, 1_000_000_000)
    c = Cdr(big_endian).i32(sec).u32(nsec).string(frame_id, frame_id_len)
    c.u32(height).u32(width).string(encoding, encoding_len, encoding_nul).u8(0)
    c.u32(width * 3 if step is None else step)
    return c.octets(data, data_len).body()


def joint_state_body(
    names: list[bytes],
    positions: list[float],
    *,
    frame_id: bytes = b"",
    frame_id_len: int | None = None,
    name_count: int | None = None,
    first_name_len: int | None = None,
    position_count: int | None = None,
    velocity: list[float] | None = None,
    big_endian: bool = False,
) -> bytes:
    sec, nsec = divmod(STAMP_NS, 1_000_000_000)
    c = Cdr(big_endian).i32(sec).u32(nsec).string(frame_id, frame_id_len)
    c.u32(len(names) if name_count is None else name_count)
    for i, n in enumerate(names):
        c.string(n, first_name_len if i == 0 else None)
    c.f64s(positions, position_count)
    return c.f64s(velocity or []).f64s([]).body()


# ---- the garbage -------------------------------------------------------------------------------


@dataclass
class Garbage:
    topic: str
    kind: str
    expect: str  # DECODE, CONTENT or EITHER
    payload: bytes


def _kinds(rng: random.Random, n_per_kind: int) -> dict[str, list[Garbage]]:
    """Every garbage payload per topic, `n_per_kind` of each kind (plus the large ones)."""
    nprng = np.random.default_rng(rng.getrandbits(32))
    pixels = nprng.integers(0, 256, size=HEIGHT * WIDTH * 3, dtype=np.uint8).tobytes()
    real_image = image_body(pixels)
    real_js = joint_state_body([b"agent_x", b"agent_y"], [250.0, 260.0])
    assert len(real_image) % 4 == 0 and len(real_js) % 4 == 0  # see "truncated"
    huge = [0x7FFFFFFF, 0xFFFFFFFF, 0x80000000, 0x40000000, 0xFFFFFFF0]
    names = [b"agent_x", b"agent_y"]
    # bodies that decode but that the node must refuse (kept under unsupported headers, so that
    # they are never accepted even by a decoder that would understand that header)
    bad_image = image_body(pixels, encoding=b"mono16")
    bad_js = joint_state_body(names, [math.nan, 1.0])
    other_types = [
        # well-formed messages of other types, sent under each topic's type name
        msgs.JointTrajectory(
            joint_names=ACTION_JOINTS,
            points=[msgs.JointTrajectoryPoint(positions=[1.0, 2.0]) for _ in range(3)],
        ).serialize(use_version_2=False),
        msgs.Clock(clock=msgs.time_from_ns(STAMP_NS)).serialize(use_version_2=False),
        msgs.TriggerResponseWire(message="ok").serialize(use_version_2=False),
        DiagnosticArray(status=[DiagnosticStatus(values=[KeyValue("k", "v")])]).serialize(use_version_2=False),
    ]

    def rand_bytes(lo: int, hi: int) -> bytes:
        return rng.randbytes(rng.randint(lo, hi))

    def big_endian(real: bytes) -> bytes:
        # the real message in big-endian CDR under a little-endian header: the first string
        # length (frame_id, 1..4) reads as 2^24..2^26
        if real is real_image:
            return image_body(pixels, big_endian=True)
        return joint_state_body(names, [250.0, 260.0], big_endian=True)

    def common(real: bytes, bad: bytes) -> dict[str, tuple[str, Callable[[], bytes]]]:
        return {
            "random_bytes": (EITHER, lambda: _on_wire(rand_bytes(5, 4096))),
            "random_body_cdr_le": (EITHER, lambda: CDR_LE + rand_bytes(1, 4096)),
            # a real message cut inside a field: the body ends early. Not in its last 3 bytes:
            # the payload travels zero-padded to a multiple of 4 bytes, and a message cut by 1 to
            # 3 bytes of zeros (the last sequence length) or pixels arrives whole (the node then
            # rightly accepts it; seen with the JointState's effort count)
            "truncated": (DECODE, lambda: CDR_LE + real[: rng.randint(1, len(real) - 4)]),
            # representation ids RustDDS does not decode (it takes CDR_BE, CDR_LE, PL_CDR_LE):
            # XCDR2 ones (0x0007 CDR2_LE, 0x0011, 0x0013, 0x0015 as RustDDS numbers them),
            # undefined ones, junk
            "unsupported_encapsulation": (
                DECODE,
                lambda: rng.choice([b"\x00\x05", b"\x00\x07", b"\x00\x0b", b"\x00\x11", b"\x00\x13", b"\x00\x15",
                                    b"\x12\x35", b"\xff\xff", b"\x01\x01"]) + rng.randbytes(2) + bad,
            ),
            "big_endian_body": (DECODE, lambda: CDR_LE + big_endian(real)),
            # PL_CDR_LE is decoded as plain CDR_LE by RustDDS: an invalid body stays invalid
            "pl_cdr_le_header": (CONTENT, lambda: b"\x00\x03\x00\x00" + bad),
            "frame_id_length_gigabytes": (
                DECODE,
                lambda: CDR_LE + (image_body(pixels, frame_id_len=rng.choice(huge)) if real is real_image
                                  else joint_state_body(names, [1.0, 2.0], frame_id_len=rng.choice(huge))),
            ),
            "frame_id_not_utf8": (
                DECODE,
                lambda: CDR_LE + (image_body(pixels, frame_id=b"\xff\xfe\x80top") if real is real_image
                                  else joint_state_body(names, [1.0, 2.0], frame_id=b"\xc3\x28")),
            ),
            "other_type_layout": (EITHER, lambda: rng.choice(other_types + [other_body(real)])),
        }

    def other_body(real: bytes) -> bytes:
        # the other topic's real message: Image bytes as a JointState and vice versa
        return CDR_LE + (real_js if real is real_image else real_image)

    image: dict[str, tuple[str, Callable[[], bytes]]] = {
        **common(real_image, bad_image),
        "encoding_length_gigabytes": (
            DECODE, lambda: CDR_LE + image_body(pixels, encoding_len=rng.choice(huge))
        ),
        "data_length_gigabytes": (
            DECODE,
            lambda: CDR_LE + image_body(pixels, data_len=rng.choice(huge + [len(pixels) + 1])),
        ),
        "encoding_not_utf8": (DECODE, lambda: CDR_LE + image_body(pixels, encoding=b"rgb\xff")),
        # lengths that are fine for CDR but claim an image of gigabytes: the data cannot hold it
        "height_gigarows": (CONTENT, lambda: CDR_LE + image_body(pixels, height=rng.choice(huge))),
        "width_gigacolumns": (CONTENT, lambda: CDR_LE + image_body(pixels, width=rng.choice(huge), step=WIDTH * 3)),
        "step_gigabytes": (CONTENT, lambda: CDR_LE + image_body(pixels, step=rng.choice(huge))),
        "unknown_encoding": (
            CONTENT,
            lambda: CDR_LE + image_body(
                pixels,
                encoding=rng.choice([b"mono16", b"garbage", b"", b"16UC3", b"RGB8", b"rgb8 ", b"bgr16",
                                     b"yuv422", b"x" * 10_000]),
            ),
        ),
        # "mono16" without its NUL: RustDDS drops the last byte (warns), "mono1" is unknown
        "encoding_without_nul": (CONTENT, lambda: CDR_LE + image_body(pixels, encoding=b"mono16", encoding_nul=False)),
        "data_shorter_than_image": (
            CONTENT, lambda: CDR_LE + image_body(pixels[: rng.randint(0, len(pixels) - 1)])
        ),
        "step_shorter_than_row": (CONTENT, lambda: CDR_LE + image_body(pixels, step=rng.randint(0, WIDTH * 3 - 1))),
        "empty_image": (
            CONTENT, lambda: CDR_LE + image_body(b"", height=rng.choice([0, HEIGHT]), width=0, step=0)
        ),
    }
    js: dict[str, tuple[str, Callable[[], bytes]]] = {
        **common(real_js, bad_js),
        "name_count_gigabytes": (
            DECODE, lambda: CDR_LE + joint_state_body(names, [1.0, 2.0], name_count=rng.choice(huge))
        ),
        "name_length_gigabytes": (
            DECODE, lambda: CDR_LE + joint_state_body(names, [1.0, 2.0], first_name_len=rng.choice(huge))
        ),
        "position_count_gigabytes": (
            DECODE, lambda: CDR_LE + joint_state_body(names, [1.0, 2.0], position_count=rng.choice(huge))
        ),
        "name_not_utf8": (DECODE, lambda: CDR_LE + joint_state_body([b"agent_\xff", b"agent_y"], [1.0, 2.0])),
        "not_finite": (
            CONTENT,
            lambda: CDR_LE + joint_state_body(
                names, rng.choice([[math.nan, 1.0], [1.0, math.inf], [-math.inf, math.nan]])
            ),
        ),
        "wrong_names": (
            CONTENT,
            lambda: CDR_LE + rng.choice([
                joint_state_body([b"x", b"y"], [1.0, 2.0]),
                joint_state_body([b"Agent_X", b"agent_y"], [1.0, 2.0]),
                joint_state_body([b"agent_y"], [1.0]),
                joint_state_body([], []),
                joint_state_body(["\u00e1gent_x".encode(), b"agent_y"], [1.0, 2.0]),
            ]),
        ),
        "names_positions_mismatch": (
            CONTENT,
            lambda: CDR_LE + rng.choice([
                joint_state_body(names, [1.0, 2.0, 3.0]),
                joint_state_body(names + [b"extra"], [1.0, 2.0]),
                joint_state_body(names, []),
            ]),
        ),
    }
    out: dict[str, list[Garbage]] = {}
    for topic, table in ((IMAGE_TOPIC, image), (PROPRIO_TOPIC, js)):
        items = [Garbage(topic, kind, exp, make()) for kind, (exp, make) in table.items() for _ in range(n_per_kind)]
        items += [Garbage(topic, "large_random_body", EITHER, CDR_LE + rng.randbytes(LARGE_BYTES))
                  for _ in range(LARGE_PER_TOPIC)]
        rng.shuffle(items)
        out[topic] = items
    return out


# ---- the node and what it publishes ------------------------------------------------------------


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for pid {pid}")


@contextmanager
def _running_node(domain: int, log_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    if not NODE.exists():
        pytest.fail(f"{NODE} is missing: run `make setup` (or set MTDP_NODE_BIN)")
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_LOCALHOST_ONLY="1")
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [str(NODE), "--ros-args", "--params-file", PARAMS, "-p", "num_inference_steps:=10"],
            cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
        )
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


@dataclass
class Report:
    level: int
    message: str
    values: dict[str, str]


class Watch:
    """Polls the node's chunks, diagnostics, liveness and RSS."""

    def __init__(self, proc: subprocess.Popen[bytes], log_path: Path, diag: DataReader, chunks: Subscription) -> None:
        self.proc, self.log_path, self.diag, self.chunks = proc, log_path, diag, chunks
        self.reports: list[Report] = []
        self.chunk_times: list[float] = []
        self.chunk_msgs: list[TrajectoryData] = []
        self.max_rss_kib = 0

    def log_tail(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:]

    def poll(self) -> None:
        assert self.proc.poll() is None, f"the node exited ({self.proc.returncode}):\n{self.log_tail()}"
        self.max_rss_kib = max(self.max_rss_kib, _rss_kib(self.proc.pid))
        for s in self.diag.take(N=64):
            if isinstance(s, DiagnosticArray) and s.status:
                st = s.status[0]
                self.reports.append(Report(int(st.level), str(st.message), {kv.key: kv.value for kv in st.values}))
        new = self.chunks.take()
        self.chunk_times += [time.monotonic()] * len(new)
        self.chunk_msgs += new

    def wait_report(self, timeout_s: float, pred: Callable[[Report], bool] = lambda r: True) -> Report:
        deadline = time.monotonic() + timeout_s
        seen = len(self.reports)
        while time.monotonic() < deadline:
            self.poll()
            for r in self.reports[seen:]:
                if pred(r):
                    return r
            seen = len(self.reports)
            time.sleep(0.02)
        raise AssertionError(f"no matching /diagnostics report in {timeout_s} s; last: "
                             f"{self.reports[-1:]}\n{self.log_tail()}")


def _rejected(r: Report, topic: str) -> int:
    return int(r.values[f"rejected[{topic}]"])


def _decode_failures_logged(log: str, topic: str) -> int:
    """The node's warnings for samples RustDDS could not deserialize on `topic`."""
    pat = re.compile(r"mtdp::ros::node.*Deserialization .*Topic = rt" + re.escape(topic) + ",")
    return sum(1 for line in log.splitlines() if pat.search(line))


# ---- tests -------------------------------------------------------------------------------------


def test_raw_writer_sends_the_payload_verbatim() -> None:
    """The framing the node test relies on: the raw writer's payload arrives byte for byte, and the
    CDR builder writes the bytes Cyclone's own serializer writes for the real types."""
    pixels = bytes(range(256)) * (HEIGHT * WIDTH * 3 // 256)
    real = msgs.Image(
        header=msgs.Header(stamp=msgs.time_from_ns(STAMP_NS), frame_id="top"),
        height=HEIGHT, width=WIDTH, encoding="rgb8", step=WIDTH * 3, data=pixels,
    ).serialize(use_version_2=False)
    assert real == CDR_LE + image_body(pixels)
    real_js = msgs.JointState(
        header=msgs.Header(stamp=msgs.time_from_ns(STAMP_NS)), name=JOINTS, position=[250.0, 260.0]
    ).serialize(use_version_2=False)
    assert real_js == CDR_LE + joint_state_body([b"agent_x", b"agent_y"], [250.0, 260.0])

    domain = 230 + os.getpid() % 3  # the topic name is this test's own: any domain will do
    dom = Domain(domain, loopback_config())
    dp = DomainParticipant(domain)
    topic = Topic(dp, "rt/malformed_input_framing_check", _RawImage)
    reader = DataReader(dp, topic, qos=_qos(True, 100))
    writer = DataWriter(dp, topic, qos=_qos(True, 100))
    rng = random.Random(SEED)
    # random headers included: 20 of them, a junk one, big-endian ones, a truncated real message
    sent = [rng.randbytes(rng.randint(5, 300)) for _ in range(20)]
    sent += [b"\xff\xfe\xab\xcd\x01", b"\x00\x00\x00\x00" + image_body(pixels), b"\x00\x02\x00\x00\x07", real[:-3]]
    for p in sent:
        _raw_write(writer, p)
    got: list[bytes] = []
    deadline = time.monotonic() + 5
    while len(got) < len(sent) and time.monotonic() < deadline:
        got += [bytes(d) for d, info in ddspy_take(reader._ref, SampleState.Any | ViewState.Any | InstanceState.Any, 64)
                if info.valid_data]
        time.sleep(0.01)
    assert got == [_on_wire(p) for p in sent]
    del writer, reader, topic, dp, dom


def test_node_survives_malformed_bytes_and_serves_good_input_after(tmp_path: Path) -> None:
    t_start = time.monotonic()
    rng = random.Random(SEED)
    garbage = _kinds(rng, n_per_kind=20)
    total_bytes = sum(len(g.payload) for items in garbage.values() for g in items)
    assert total_bytes < 8 * 2**20  # what RSS_GROWTH_LIMIT_MIB's reasoning assumes
    assert all(g.payload == _on_wire(g.payload) for v in garbage.values() for g in v)
    burst = {t: [_on_wire(rng.randbytes(rng.randint(5, 2048))) for _ in range(BURST_PER_TOPIC)] for t in garbage}

    domain = _domain_id()
    log_path = tmp_path / "node.log"
    with _running_node(domain, log_path) as proc:
        # the bridge's own transport for the good input and the chunks, a participant of ours
        # for the garbage and /diagnostics
        transport = CycloneTransport(domain, loopback=True)
        dp = DomainParticipant(domain)
        raw_writers: dict[str, DataWriter] = {
            IMAGE_TOPIC: DataWriter(dp, Topic(dp, "rt" + IMAGE_TOPIC, _RawImage), qos=_qos(True, 200)),
            PROPRIO_TOPIC: DataWriter(dp, Topic(dp, "rt" + PROPRIO_TOPIC, _RawJointState), qos=_qos(True, 200)),
        }
        diag = DataReader(dp, Topic(dp, "rt" + DIAG_TOPIC, DiagnosticArray), qos=_qos(True, 100))
        chunks = transport.subscription(CHUNK_TOPIC, "trajectory", QosSpec(reliable=True, depth=100))
        good_image = transport.publisher(IMAGE_TOPIC, "image", QosSpec(reliable=True, depth=5))
        good_js = transport.publisher(PROPRIO_TOPIC, "joint_state", QosSpec(reliable=True, depth=5))
        watch = Watch(proc, log_path, diag, chunks)
        try:
            _run(watch, raw_writers, diag, chunks, good_image, good_js, garbage, burst, t_start)
        finally:
            transport.close()
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=10)
        log = log_path.read_text(errors="replace")
        assert rc == 0, f"the node exited with {rc} on SIGINT:\n{log[-4000:]}"
        assert "panicked" not in log, log[-4000:]


def _run(
    watch: Watch,
    raw_writers: dict[str, DataWriter],
    diag: DataReader,
    chunks: Subscription,
    good_image: Publisher,
    good_js: Publisher,
    garbage: dict[str, list[Garbage]],
    burst: dict[str, list[bytes]],
    t_start: float,
) -> None:
    # 1. everything matched, the node reporting, nothing accepted or rejected yet
    deadline = time.monotonic() + 30
    while not (
        all(w.get_matched_subscriptions() for w in raw_writers.values())
        and diag.get_matched_publications()
        and chunks.matched_count()
        and good_image.matched_count()
        and good_js.matched_count()
    ):
        assert time.monotonic() < deadline, f"the node's endpoints were not matched:\n{watch.log_tail()}"
        watch.poll()
        time.sleep(0.05)
    first = watch.wait_report(15)
    for t in garbage:
        assert _rejected(first, t) == 0 and first.values[f"obs_age_s[{t}]"] == "never", first
    rss_before = watch.max_rss_kib = _rss_kib(watch.proc.pid)
    n_reports_before = len(watch.reports)

    # 2. the garbage, the topics interleaved, paced, then an unpaced burst
    order = [g for pair in zip(garbage[IMAGE_TOPIC], garbage[PROPRIO_TOPIC], strict=False) for g in pair]
    n = min(len(v) for v in garbage.values())
    order += [g for v in garbage.values() for g in v[n:]]
    for i, g in enumerate(order):
        _raw_write(raw_writers[g.topic], g.payload)
        if i % 8 == 0:
            watch.poll()
        time.sleep(SEND_GAP_S)
    for pair in zip(*burst.values(), strict=True):
        for t, p in zip(burst, pair, strict=True):
            _raw_write(raw_writers[t], p)
    # let the node work through its queues: two equal reports in a row, the last one > 1.5 s
    # after the last send (the report period is 1 s)
    t_sent = time.monotonic()
    prev: Report | None = None
    while True:
        r = watch.wait_report(5)
        if prev is not None and time.monotonic() - t_sent > 1.5 and all(
            _rejected(r, t) == _rejected(prev, t) for t in garbage
        ):
            break
        prev = r
        assert time.monotonic() - t_sent < 15, f"rejections did not settle: {[x.values for x in watch.reports[-3:]]}"
    settled = r
    watch.poll()
    rss_after = _rss_kib(watch.proc.pid)
    garbage_reports = watch.reports[n_reports_before:]

    # 3. what the garbage did
    sent = {t: {e: sum(1 for g in v if g.expect == e) for e in (DECODE, CONTENT, EITHER)} for t, v in garbage.items()}
    for t, payloads in burst.items():
        sent[t][EITHER] += len(payloads)
    log = watch.log_path.read_text(errors="replace")
    decode_logged = {t: _decode_failures_logged(log, t) for t in garbage}
    summary = (
        f"sent {sent}; rejected {[_rejected(settled, t) for t in garbage]}; decode failures logged "
        f"{decode_logged}; RSS {rss_before} -> {rss_after} KiB (max {watch.max_rss_kib}); "
        f"last report {settled}"
    )
    print(summary)
    assert not watch.chunk_msgs, f"chunk(s) published from garbage: {watch.chunk_msgs[:2]}\n{summary}"
    for r in garbage_reports:
        assert r.values["chunks_published"] == "0", r
        for t in garbage:  # no garbage sample was ever accepted into the observation history
            assert r.values[f"obs_age_s[{t}]"] == "never", r
    growth_mib = (watch.max_rss_kib - rss_before) / 1024
    assert growth_mib < RSS_GROWTH_LIMIT_MIB, summary
    for t in garbage:
        counted = sent[t][CONTENT] + (sent[t][DECODE] if DECODE_ERRORS_COUNTED else 0)
        rejected = _rejected(settled, t)
        assert MIN_SEEN_FRACTION * counted <= rejected <= counted + sent[t][EITHER], (t, summary)
        assert settled.values.get(f"last_rejection[{t}]"), (t, settled)
        # while garbage came in, a report was an ERROR naming the topic
        assert any(r.level == DIAG_ERROR and t in r.message for r in garbage_reports), (t, garbage_reports[-3:])
        if not DECODE_ERRORS_COUNTED:
            # the node did get the undecodable payloads (and only logged them)
            assert MIN_SEEN_FRACTION * sent[t][DECODE] <= decode_logged[t] <= sent[t][DECODE] + sent[t][EITHER], (
                t, summary)
    assert int(settled.values["rejected_total"]) == sum(_rejected(settled, t) for t in garbage), settled

    # 4. good input right after: camera + proprio at 10 Hz, chunks within the bound
    watch.poll()
    assert not watch.chunk_msgs, "a chunk arrived before any good input"
    t_good = time.monotonic()
    img_rng = np.random.default_rng(SEED)
    k = 0
    while len(watch.chunk_msgs) < 2:
        assert time.monotonic() - t_good < GOOD_INPUT_CHUNK_TIMEOUT_S, (
            f"no chunk {GOOD_INPUT_CHUNK_TIMEOUT_S} s into good input; reports {watch.reports[-2:]}\n"
            f"{watch.log_tail()}")
        stamp = time.time_ns()
        frame = img_rng.integers(0, 256, size=(HEIGHT, WIDTH, 3), dtype=np.uint8)
        good_image.publish(ImageData(stamp_ns=stamp, frame_id="top", image=frame))
        good_js.publish(JointStateData(stamp_ns=stamp, names=JOINTS, position=np.array([250.0 + k, 260.0 - k])))
        k += 1
        next_t = t_good + 0.1 * k
        while time.monotonic() < next_t:
            watch.poll()
            time.sleep(0.01)
    first_chunk_s = watch.chunk_times[0] - t_good
    chunk = watch.chunk_msgs[0]
    assert list(chunk.joint_names) == ACTION_JOINTS, chunk
    positions = np.asarray(chunk.positions)
    assert positions.ndim == 2 and positions.shape[0] >= 1 and positions.shape[1] == 2, chunk
    assert np.isfinite(positions).all(), chunk
    after = watch.wait_report(5, lambda r: int(r.values["chunks_published"]) >= 1)
    for t in garbage:  # good input is not rejected, and is accepted
        assert _rejected(after, t) == _rejected(settled, t), (t, after)
        assert after.values[f"obs_age_s[{t}]"] != "never", after
    print(f"first chunk {first_chunk_s:.2f} s after good input began; RSS after good input "
          f"{_rss_kib(watch.proc.pid)} KiB; test wall time {time.monotonic() - t_start:.1f} s")
