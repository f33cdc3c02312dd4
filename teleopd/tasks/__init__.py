"""
Fixed-rate tasks: one module per rate, wiring only (read -> step -> write).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from teleopd.app.daemon import Daemon


def build_tasks(d: Daemon) -> list[tuple[str, Callable[[], Awaitable[None]]]]:
    """The task list for this configuration (optional devices add their tasks)."""
    from teleopd.tasks import arm_control, feedback, ft_acquisition, startup, status, thermometer

    tasks: list[tuple[str, Callable[[], Awaitable[None]]]] = [
        ("arm_control", arm_control.make(d)),
        ("status", status.make(d)),
    ]
    if d.thermometer is not None:
        tasks.append(("thermometer", thermometer.make(d)))
    if d.ft is not None:
        tasks.append(("ft", ft_acquisition.make(d)))
        tasks.append(("feedback", feedback.make(d)))
    tasks.append(("startup", startup.make(d)))
    tasks.extend(d.extra_tasks)
    return tasks
