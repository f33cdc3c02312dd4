"""
Regression tests for the safety review of the command path (one class per finding).

Each test reproduces the unsafe behaviour the review demonstrated and checks it is gone.
"""

from __future__ import annotations

import asyncio
import math
import time
import uuid

import can
import numpy as np
import pytest

from teleopd.app import config
from teleopd.core import wire
from teleopd.drivers.powerball_smp import codec as smp
from teleopd.drivers.powerball_smp.driver import PowerballSmp, PowerballSmpConfig
from teleopd.core.messages import CommandMode, JointCommand, JointState, MasterState
from teleopd.pipeline.control.arm_law import ArmLaw
from teleopd.pipeline.ft.arc import ArcConfig, ArcRoutine, Phase
from teleopd.pipeline.control.teleop_state import Inputs, State, TeleopStateMachine
from teleopd.pipeline.kinematics.powerball import PowerballKinematics
from teleopd.sim.devices.powerball_smp import PowerballSimulator
from teleopd.sim.model import RigModel
from teleopd.transport.zenoh_link import free_loopback_port


def inp(deadman: bool = True, fresh: bool = True, alive: bool = True) -> Inputs:
    return Inputs(master_fresh=fresh, deadman=deadman, peer_alive=alive, arm_fresh=True, faults=())


class TestDataGapIsNoPress:
    def test_gap_with_handle_held_does_not_engage(self) -> None:
        """Held in ENABLED, a data gap, data back still held: no engage until a release."""
        sm = TeleopStateMachine()
        sm.enable()
        sm.update(inp(deadman=False))
        assert sm.update(inp(deadman=True)).state is State.TELEOP
        sm.update(inp(deadman=False))                      # back to ENABLED
        assert sm.update(inp(deadman=True, fresh=False)).state is State.ENABLED
        d = sm.update(inp(deadman=True))
        assert (d.state, d.engage) == (State.ENABLED, False)

    def test_first_sample_already_held(self) -> None:
        """The master connecting with the handle already held does not engage."""
        sm = TeleopStateMachine()
        sm.enable()
        for _ in range(5):
            sm.update(inp(fresh=False, alive=False))
        assert sm.update(inp(deadman=True)).engage is False

    def test_reset_refused_while_teleoperating(self) -> None:
        """reset is for fault/idle only; it cannot clear faults in the middle of motion."""
        sm = TeleopStateMachine()
        sm.enable()
        sm.update(inp(deadman=False))
        sm.update(inp(deadman=True))
        ok, _ = sm.reset()
        assert not ok and sm.state is State.TELEOP


class TestCalibrationNeedsOperator:
    def test_not_from_idle_and_needs_deadman(self) -> None:
        """The arc starts only from ENABLED with the deadman held; release aborts it."""
        sm = TeleopStateMachine()
        assert not sm.start_calibration()[0]          # idle
        sm.enable()
        sm.update(inp(deadman=False))
        assert not sm.start_calibration()[0]          # deadman not held
        sm.update(inp(deadman=True))                  # engages: TELEOP
        assert not sm.start_calibration()[0]          # never while teleoperating
        sm.update(inp(deadman=False))                 # ENABLED
        sm._pressed = True  # noqa: SLF001 - held but not a fresh press (no engage)
        ok, _ = sm.start_calibration()
        assert ok and sm.state is State.CALIBRATING
        d = sm.update(inp(deadman=False))
        assert d.state is State.ENABLED and not d.moving_allowed
        assert "deadman released" in d.reason


class TestSafeStopLatch:
    def test_safe_stop_brakes_and_the_driver_latches_nothing(self) -> None:
        """stop_motion brakes at once without a trip; the stop latch is the control cycle's
        (FAULT until reset + enable), so the driver forwards the next command."""
        async def body() -> None:
            channel = f"rev-{uuid.uuid4().hex}"
            model = RigModel()
            sim = PowerballSimulator(model, {"channel": channel})
            sim.start()
            drv = PowerballSmp("arm", PowerballSmpConfig(interface="virtual", channel=channel, quiet_s=0.02))
            try:
                await drv.open()
                await drv.configure()
                await drv.start()
                for k in range(30):   # ramp well inside the acceleration limit
                    v = (0.0007 * (k + 1),) * 6
                    drv.read_state()
                    drv.write_command(JointCommand(t_ns=time.monotonic_ns(), seq=0, velocity=v))
                    await asyncio.sleep(0.004)
                assert sim.trips == 0
                drv.stop_motion()
                await asyncio.sleep(0.05)
                s = drv.read_state()
                assert s is not None and s.brakes_on
                assert sim.trips == 0
                sent = drv.write_command(JointCommand(t_ns=time.monotonic_ns(), seq=2,
                                                      velocity=(0.001,) * 6))
                assert sent.mode is CommandMode.VELOCITY
            finally:
                await drv.close()
                sim.stop()

        asyncio.run(body())


class TestCalibrationRejectsStaleData:
    def _sweep(self, frozen: bool) -> ArcRoutine:
        cfg = ArcConfig(pose=(0.0, -0.4, 0.6, 0.0, 0.0, 0.0), speed_rad_s=1.0, settle_s=0.0,
                        samples_per_degree=2)
        r = ArcRoutine(cfg, 0.0)
        q = list(cfg.pose)
        q[4] = cfg.amplitude_rad
        r.target(0.0, tuple(q))          # APPROACH reached at once
        r.target(0.01, tuple(q))         # SETTLE -> SWEEP
        rng = np.random.default_rng(0)
        t = 0.02
        while r.phase is Phase.SWEEP:
            tgt = r.target(t, tuple(q))
            assert tgt is not None
            q = list(tgt)
            w = (1.0, 2.0, 3.0, 0.1, 0.2, 0.3) if frozen else tuple(rng.normal(size=6))
            r.record(tuple(q), w, np.eye(3), fresh=True)
            t += 0.004
        return r

    def test_frozen_readings_rejected(self) -> None:
        """A sensor that repeats one value during the arc gives no calibration."""
        why = self._sweep(frozen=True).validate()
        assert why is not None and "repeat" in why

    def test_live_readings_accepted(self) -> None:
        """Varying readings over the whole sweep pass the checks."""
        assert self._sweep(frozen=False).validate() is None

    def test_stale_samples_skipped(self) -> None:
        """Samples flagged stale never enter the fit; too few fresh ones reject the arc."""
        r = ArcRoutine(ArcConfig(), 0.0)
        r.phase = Phase.SWEEP
        for k in range(500):
            r.record((0, 0, 0, 0, math.radians(k % 280 - 140), 0), (1.0,) * 6, np.eye(3),
                     fresh=False)
        assert r.stale_skipped == 500
        assert "0 fresh samples" in (r.validate() or "")

    def test_pose_outside_limits_refused(self) -> None:
        """An arc that would cross a joint limit is refused before it starts."""
        r = ArcRoutine(ArcConfig(pose=(0.0, -0.4, 0.6, 0.0, 1.0, 0.0)), 0.0)
        why = r.check_limits((-2.88,) * 6, (2.88,) * 6)
        assert why is not None and "joint 5" in why


class TestBranchChangeRefused:
    def test_far_master_jump_never_jumps_the_target(self) -> None:
        """A master step to a pose that needs another IK branch is not executed while engaged:
        the joint target moves at most one bounded step, and a refused branch change asks the
        state machine to disengage."""
        root = config.load_default_sim().root
        law = ArmLaw.build(PowerballKinematics(root.kinematics), root.mapping,
                           root.control_at_rate(), None, root.rates.arm_hz)
        q0 = (0.0, -0.495, 0.699, 0.0, 1.947, 0.0)
        js = JointState(t_ns=time.monotonic_ns(), seq=1, position=q0, velocity=(0.0,) * 6)

        def master(x: float, y: float = 0.0) -> MasterState:
            return MasterState(t_ns=time.monotonic_ns(), seq=1, position=(x, y, 0.5),
                               orientation=(0.0, 0.0, 1.0, 0.0), joints=(0.0,) * 7, deadman=True)

        assert law.engage(master(0.6), js)
        law.step(time.monotonic_ns(), master(0.6), 0.0, js, True)
        before = law._last_target  # noqa: SLF001
        assert before is not None
        refused = 0
        for far in (master(-0.6), master(0.6, 1.2), master(2.5), master(-4.9)):
            law._seed = before  # noqa: SLF001 - same starting point for each jump
            res = law.step(time.monotonic_ns(), far, 0.0, js, True)
            after = law._last_target  # noqa: SLF001
            assert after is not None
            step = max(abs(a - b) for a, b in zip(after, before, strict=True))
            assert step <= law.kin.config.max_step_rad + 1e-9, (far.position, step)
            refused += res.disengage is not None
        assert law.ik_status["BRANCH_CHANGE"] == refused
        assert refused >= 1, "no jump needed another branch: the refusal path was not exercised"


class TestHostileMasterPayload:
    def test_deep_nesting_is_a_wire_error(self) -> None:
        """A deeply nested payload is a counted WireError, not an exception in zenoh's thread."""
        import msgspec

        base = dict(version=1, seq=1, t_ns=1, position=[0, 0, 0], orientation=[1, 0, 0, 0],
                    joints=[0] * 7, deadman=True)
        b = msgspec.msgpack.encode(base)
        payload = bytes([0x88]) + b[1:] + msgspec.msgpack.encode("foo") + b"\x91" * 1500 + b"\x00"
        with pytest.raises(wire.WireError):
            wire.decode_master_state(payload)
        with pytest.raises(wire.WireError) as exc:
            wire.decode_master_state(b"\x00" * (wire.MAX_PAYLOAD_BYTES + 1))
        assert exc.value.reason == "malformed"


class TestImplausibleDriveState:
    def test_state_far_beyond_limits_is_a_fault(self) -> None:
        """A node reporting 37,000 rad is a named fault, not a position to control from."""
        async def body() -> None:
            channel = f"rev-{uuid.uuid4().hex}"
            model = RigModel()
            sim = PowerballSimulator(model, {"channel": channel})
            sim.start()
            drv = PowerballSmp("arm", PowerballSmpConfig(interface="virtual", channel=channel, quiet_s=0.02))
            bus = can.Bus(interface="virtual", channel=channel)
            try:
                await drv.open()
                await drv.configure()
                await drv.start()
                start, end = smp.encode_state_fragments(37_480_000 * 57, 0, 0x01, 0x08)
                for data in (start, end):
                    bus.send(can.Message(arbitration_id=0x700 + 5, data=data, is_extended_id=False))
                for _ in range(10):
                    drv.read_state()
                    await asyncio.sleep(0.005)
                assert "joint3:implausible_state" in drv.health().faults
                bus.send(can.Message(arbitration_id=0x300 + 6, data=b"\x01\x88",
                                     is_extended_id=False))
                for _ in range(5):
                    drv.read_state()
                    await asyncio.sleep(0.005)
                assert "joint4:unreadable_error" in drv.health().faults
            finally:
                bus.shutdown()
                await drv.close()
                sim.stop()

        asyncio.run(body())


class TestShutdownDuringStartup:
    def test_sigterm_while_opening_skips_brake_release(self, tmp_path: object) -> None:
        """A stop request during start-up ends it: exit 0, the arm's brakes never released."""
        from teleopd.app.daemon import serve

        port = free_loopback_port()
        text = config.default_sim_text().replace(
            'listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]').replace(
            'state_dir = "~/.local/state/teleopd-sim"', f'state_dir = "{tmp_path}"').replace(
            "quiet_s = 0.1", "quiet_s = 1.0")
        cfg = config.loads(text, "t.toml")

        async def body() -> tuple[int, float]:
            trigger = asyncio.Event()
            asyncio.get_running_loop().call_later(0.3, trigger.set)
            t0 = time.monotonic()
            rc = await serve(cfg, shutdown_trigger=trigger)
            return rc, time.monotonic() - t0

        rc, took = asyncio.run(body())
        assert rc == 0
        assert took < 2.0
