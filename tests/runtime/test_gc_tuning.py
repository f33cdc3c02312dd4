"""
Process tuning helpers: config validation, GC freeze, and never-fatal privileged steps.

SCHED_FIFO and mlockall are not applied here (the test process would keep them); their
refusal path is exercised with arguments the kernel rejects.
"""

from __future__ import annotations

import ctypes
import gc
import os
import sys

import pytest
from pydantic import ValidationError
from structlog.testing import capture_logs

from teleopd.runtime.gc_tuning import (
    RealtimeConfig,
    apply_realtime,
    freeze_after_startup,
    try_cpu_affinity,
    try_sched_fifo,
    try_timer_slack,
)

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux only")


class TestRealtimeConfig:
    def test_defaults_only_freeze(self) -> None:
        """By default only the (free) GC freeze is on; privileged steps are opt-in."""
        cfg = RealtimeConfig()
        assert (cfg.gc_freeze, cfg.sched_fifo_priority, cfg.mlockall, cfg.cpu_affinity) == (
            True, None, False, None)

    def test_rejects_unknown_and_out_of_range(self) -> None:
        """Unknown keys and priorities outside 1..99 are validation errors."""
        with pytest.raises(ValidationError):
            RealtimeConfig(sched_fifo=True)  # type: ignore[call-arg]
        with pytest.raises(ValidationError):
            RealtimeConfig(sched_fifo_priority=0)
        with pytest.raises(ValidationError):
            RealtimeConfig(sched_fifo_priority=100)

    def test_fields_are_documented(self) -> None:
        """Field docstrings become schema descriptions (for check-config / docs)."""
        assert "SCHED_FIFO" in (RealtimeConfig.model_fields["sched_fifo_priority"].description
                                or "")


class TestHelpers:
    def test_freeze_moves_objects_to_permanent_generation(self) -> None:
        """freeze_after_startup() leaves a non-empty permanent generation."""
        try:
            assert freeze_after_startup() > 0
            assert gc.get_freeze_count() > 0
        finally:
            gc.unfreeze()

    def test_refused_fifo_is_logged_not_raised(self) -> None:
        """An invalid priority is refused by the kernel: False and a warning, no exception."""
        with capture_logs() as logs:
            assert try_sched_fifo(1000) is False
        assert [e["event"] for e in logs] in (["sched_fifo_refused"],
                                              ["sched_fifo_unavailable"])

    @linux_only
    def test_affinity_to_current_set(self) -> None:
        """Pinning to the CPUs we already have succeeds; an impossible CPU is refused."""
        current = sorted(os.sched_getaffinity(0))
        assert try_cpu_affinity(current) is True
        with capture_logs() as logs:
            assert try_cpu_affinity([4096]) is False
        assert logs[0]["event"] == "cpu_affinity_refused"
        assert sorted(os.sched_getaffinity(0)) == current

    @linux_only
    def test_timer_slack_default_value(self) -> None:
        """Setting a slack works and prctl(PR_GET_TIMERSLACK) reads it back; then restored."""
        libc = ctypes.CDLL(None)
        before = libc.prctl(30, 0, 0, 0, 0)   # PR_GET_TIMERSLACK
        try:
            assert try_timer_slack(20_000) is True
            assert libc.prctl(30, 0, 0, 0, 0) == 20_000
        finally:
            try_timer_slack(before)

    def test_apply_reports_what_took_effect(self) -> None:
        """apply_realtime returns one entry per requested step."""
        cfg = RealtimeConfig(switch_interval_s=sys.getswitchinterval(), gc_freeze=True)
        try:
            done = apply_realtime(cfg)
        finally:
            gc.unfreeze()
        assert done == {"switch_interval": True, "gc_freeze": True}
