"""SIGTERM stops the bridge's step loop even when the handler's raise lands in a C callback that
drops it (pymunk's drawing while PushT renders)."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator

import pytest

from sim_bridge_py import termination
from sim_bridge_py.bridge import ZeroPolicy, run_episode
from sim_bridge_py.config import load_config, make_env


@pytest.fixture
def sigterm_handler() -> Iterator[None]:
    previous = signal.signal(signal.SIGTERM, termination.on_sigterm)
    yield
    signal.signal(signal.SIGTERM, previous)
    termination.clear()


def test_a_dropped_raise_still_stops_the_next_step(sigterm_handler: None) -> None:
    # what a cffi callback does with an exception: print it and go on
    try:
        os.kill(os.getpid(), signal.SIGTERM)
    except termination.Terminated:
        pass
    assert termination.requested()
    # a second SIGTERM must not interrupt the clean-up
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
    env = make_env(load_config("pusht"))
    with pytest.raises(termination.Terminated):
        run_episode(env, ZeroPolicy(), seed=0, episode=0, max_steps=5)


def test_except_exception_does_not_swallow_it() -> None:
    caught = ""
    try:
        try:
            raise termination.Terminated("signal 15")
        except Exception:  # noqa: BLE001 - the clean-up pattern the bridge's libraries use
            caught = "Exception"
    except termination.Terminated:
        caught = "Terminated"
    assert caught == "Terminated"
