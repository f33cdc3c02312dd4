"""
Ordinary scheduling for the daemon's helper processes (calibration fits, reports).

A child inherits its parent's scheduling policy: started from the daemon's SCHED_FIFO loop, a
fit or a matplotlib report would run *above* the simulator and every ordinary process and
starve them for a second or more.  The first thing such a child does is drop back to
SCHED_OTHER at a low priority -- before it imports anything heavy, which is why this module
imports nothing but ``os`` and ``runpy``::

    python -m teleopd.runtime.ordinary <module> [args...]     # run <module> as __main__

``drop_realtime`` is also the initializer of the daemon's fit worker pool.
"""

from __future__ import annotations

import os
import runpy
import sys

NICE = 10
"""Niceness of a helper process: below the daemon and the simulators."""


def drop_realtime() -> None:
    """SCHED_OTHER and ``NICE`` for this process; never fails (not Linux: nothing to do)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        os.nice(NICE)
    except OSError:
        pass


def main(argv: list[str]) -> None:
    if not argv:
        raise SystemExit("usage: python -m teleopd.runtime.ordinary <module> [args...]")
    drop_realtime()
    sys.argv = argv
    runpy.run_module(argv[0], run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main(sys.argv[1:])
