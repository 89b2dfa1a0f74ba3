"""Scripted experts using privileged simulator state."""

from __future__ import annotations

from typing import Any


def make_expert(task: str) -> Any:
    if task == "pusht":
        from .pusht_expert import PushTExpert

        return PushTExpert()
    from .robosuite_experts import make_robosuite_expert

    return make_robosuite_expert(task)
