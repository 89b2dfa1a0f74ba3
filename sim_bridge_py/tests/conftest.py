from __future__ import annotations

import itertools
import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

_domain_counter = itertools.count()


def unique_domain_id() -> int:
    """A ROS domain id unlikely to collide with other runs on a shared host (ids 1..232 are valid)."""
    return 101 + (os.getpid() * 7 + next(_domain_counter)) % 120


@pytest.fixture
def dds_domain(monkeypatch: pytest.MonkeyPatch) -> int:
    domain = unique_domain_id()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    # loopback-only unicast discovery (our built-in config) unless the caller forces something else
    monkeypatch.delenv("CYCLONEDDS_URI", raising=False)
    return domain


@pytest.fixture
def python_exe() -> str:
    return sys.executable


REPO = Path(__file__).resolve().parents[2]
