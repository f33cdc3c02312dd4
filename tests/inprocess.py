"""
The daemon in-process on the simulated rig (``serve`` with its own shutdown trigger), so a test
can reach the wire-level simulators' fault injection and the simulated operator.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path

from teleopd.app import config
from teleopd.app.daemon import serve
from teleopd.app.root import Rig
from teleopd.transport.zenoh_link import free_loopback_port


INPROCESS: tuple[tuple[str, str], ...] = (
    # the simulators and the operator inside the daemon (and so inside pytest), where a test can
    # reach their fault injection directly; no SCHED_FIFO for the test process
    ("own_process = true                          # the simulators",
     "own_process = false                         # the simulators"),
    ("own_process = true                          # the scripted operator",
     "own_process = false                         # the scripted operator"),
    ("sched_fifo_priority = 40", "# sched_fifo_priority = 40"),
    # in-process the simulators share pytest's GIL with the daemon: wider staleness margins so
    # a loaded machine does not fault a test about something else (the reactions under test
    # are far slower than this)
    ('quiet_s = 0.1, stale_after_s = 0.1 }', 'quiet_s = 0.1, stale_after_s = 0.3 }'),
    ("joint_state_max_age_s = 0.1", "joint_state_max_age_s = 0.3"),
)
"""The in-process layout: the packaged simulated rig with its simulators inside the daemon."""


def sim_config(tmp: Path, prefix: str, *replace: tuple[str, str]) -> config.Config:
    """The packaged simulated rig, in-process, on a free loopback port, ``tmp`` as state dir."""
    port = free_loopback_port()
    text = config.default_sim_text()
    for old, new in (('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]'),
                     ('prefix = "teleopd/sim"', f'prefix = "{prefix}"'),
                     ('state_dir = "~/.local/state/teleopd-sim"', f'state_dir = "{tmp}"'),
                     *INPROCESS, *replace):
        assert old in text, old
        text = text.replace(old, new)
    return config.loads(text, f"{prefix.replace('/', '-')}.toml")


async def until(pred: Callable[[], bool], timeout_s: float, what: str, d: Rig) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return
        await asyncio.sleep(0.02)
    assert d.cycle is not None and d.status is not None
    raise AssertionError(f"timed out waiting for {what}: {d.cycle.sm.state.value} "
                         f"({d.cycle.sm.reason}); {d.status.status()}")


@asynccontextmanager
async def serving(cfg: config.Config, out: dict[str, object]) -> AsyncIterator[Rig]:
    """The running daemon; on exit it is shut down and its exit code stored in ``out["rc"]``."""
    trigger = asyncio.Event()
    ready: asyncio.Future[Rig] = asyncio.get_running_loop().create_future()
    task = asyncio.create_task(serve(cfg, shutdown_trigger=trigger, on_ready=ready.set_result))
    d = await asyncio.wait_for(ready, 20.0)
    try:
        yield d
    finally:
        trigger.set()
        out["rc"] = await asyncio.wait_for(task, 10.0)
