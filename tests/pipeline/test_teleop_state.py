"""The operator state machine never resumes motion without a fresh deadman press."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from teleopd.pipeline.control.teleop_state import Inputs, State, TeleopStateMachine


def inp(deadman: bool = True, fresh: bool = True, alive: bool = True, arm: bool = True,
        faults: tuple[str, ...] = ()) -> Inputs:
    return Inputs(master_fresh=fresh, deadman=deadman, peer_alive=alive, arm_fresh=arm,
                  faults=faults)


class TestTeleopStateMachine:
    def test_engage_needs_press_after_enable(self) -> None:
        """A deadman already held when enabling does not engage; release then press does."""
        sm = TeleopStateMachine()
        assert sm.update(inp()).state is State.IDLE
        sm.enable()
        assert sm.update(inp(deadman=True)).state is State.ENABLED
        assert sm.update(inp(deadman=False)).state is State.ENABLED
        d = sm.update(inp(deadman=True))
        assert (d.state, d.engage, d.moving_allowed) == (State.TELEOP, True, True)
        assert sm.update(inp(deadman=True)).engage is False

    def test_link_loss_needs_reengage(self) -> None:
        """After link loss the arm stays held even when the link returns with the deadman held."""
        sm = TeleopStateMachine()
        sm.enable()
        sm.update(inp(deadman=False))
        sm.update(inp(deadman=True))
        assert sm.update(inp(fresh=False, deadman=False)).state is State.HOLD
        assert sm.update(inp(deadman=True)).state is State.HOLD
        assert sm.update(inp(deadman=False)).state is State.ENABLED
        assert sm.update(inp(deadman=True)).state is State.TELEOP

    def test_fault_latches_until_reset(self) -> None:
        """A drive fault latches FAULT; enable is refused until reset and faults are gone."""
        sm = TeleopStateMachine()
        sm.enable()
        assert sm.update(inp(faults=("joint3:TOO_FAST",))).state is State.FAULT
        ok, _ = sm.enable()
        assert not ok
        sm.reset()
        assert sm.state is State.IDLE
        sm.update(inp(faults=("joint3:TOO_FAST",)))
        ok, msg = sm.enable()
        assert not ok and "joint3:TOO_FAST" in msg
        sm.update(inp(deadman=False))
        assert sm.enable()[0]

    @settings(max_examples=300, deadline=None)
    @given(st.lists(st.tuples(st.booleans(), st.booleans(), st.booleans()), min_size=1,
                    max_size=60))
    def test_teleop_only_after_rising_edge(self, seq: list[tuple[bool, bool, bool]]) -> None:
        """Property: every entry into TELEOP is on a tick whose deadman is a fresh press."""
        sm = TeleopStateMachine()
        sm.enable()
        prev_pressed = True
        prev_state = sm.state
        for deadman, fresh, alive in seq:
            d = sm.update(inp(deadman=deadman, fresh=fresh, alive=alive))
            pressed = deadman and fresh
            if d.state is State.TELEOP and prev_state is not State.TELEOP:
                assert pressed and not prev_pressed and alive
                assert d.engage
            if d.state is State.TELEOP:
                assert pressed and alive
            prev_pressed, prev_state = pressed, d.state
