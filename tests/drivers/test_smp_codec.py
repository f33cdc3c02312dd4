"""
SMP frame encode/decode (protocols.md §3): byte-exact examples and round-trip properties.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from teleopd.drivers.powerball_smp import codec as smp
from teleopd.drivers.powerball_smp.codec import Cmd

int32s = st.integers(-(2**31), 2**31 - 1)


class TestEncoding:
    @pytest.mark.parametrize("built,expected", [
        (smp.encode_move_vel(10_000), "05b510270000"),            # MOVE_VEL +10 °/s
        (smp.encode_simple(Cmd.CMD_ACK), "018b"),
        (smp.encode_simple(Cmd.CMD_STOP), "0191"),
        (smp.encode_get_config(0x09), "028009"),                 # GET_CONFIG max speed
        (smp.encode_get_state(3, 3), "06950300000003"),          # broadcast every 3 ms, pos+vel
        (smp.encode_get_state(0, 3), "06950000000003"),          # stop broadcasting
    ])
    def test_examples_from_protocols_md(self, built: bytes, expected: str) -> None:
        """The encoder reproduces the documented example frames byte for byte."""
        assert expected == built.hex()

    def test_move_pos_example_layout(self) -> None:
        """−105000 mdeg encodes little-endian as documented (D8 65 FE FF)."""
        assert "d865feff" == smp.encode_set_target(Cmd.MOVE_POS, -105_000)[2:].hex()

    def test_int32_saturates(self) -> None:
        """Out-of-range values saturate instead of wrapping to the opposite sign."""
        assert smp.int32_at(smp.encode_move_vel(2**40), 2) == 2**31 - 1
        assert smp.int32_at(smp.encode_move_vel(-(2**40)), 2) == -(2**31)


class TestStateReply:
    @given(int32s, int32s, st.integers(0, 255), st.integers(0, 255))
    def test_fragments_round_trip(self, pos: int, vel: int, state: int, err: int) -> None:
        """FRAG_START + FRAG_END reassemble to the encoded position, velocity, state, error."""
        a, b = smp.encode_state_fragments(pos, vel, state, err)
        asm = smp.StateAssembler()
        assert asm.feed(a) is None
        assert smp.StateSample(pos, vel, state, err) == asm.feed(b)
        assert (8, 7) == (len(a), len(b))

    def test_orphan_end_is_counted_not_guessed(self) -> None:
        """A FRAG_END without START yields nothing and counts an orphan."""
        _, b = smp.encode_state_fragments(1, 2, 3, 8)
        asm = smp.StateAssembler()
        assert asm.feed(b) is None
        assert 1 == asm.orphans

    def test_double_start_drops_the_first(self) -> None:
        """A lost FRAG_END: the second START replaces the first, counted."""
        a1, _ = smp.encode_state_fragments(1, 2, 3, 8)
        a2, b2 = smp.encode_state_fragments(100, 200, 3, 8)
        asm = smp.StateAssembler()
        asm.feed(a1)
        asm.feed(a2)
        sample = asm.feed(b2)
        assert sample is not None and 100 == sample.pos_mdeg
        assert 1 == asm.orphans

    @pytest.mark.parametrize("data", [b"", b"\x01", bytes([7, 0x84, 0x95, 1, 2]),
                                      bytes([6, 0x86, 1, 2])])
    def test_truncated_frames_raise_decode_error(self, data: bytes) -> None:
        """Truncated frames raise SmpDecodeError (the driver counts them), never IndexError."""
        with pytest.raises(smp.SmpDecodeError):
            smp.StateAssembler().feed(data)

    @given(st.binary(max_size=8))
    def test_garbage_never_crashes(self, data: bytes) -> None:
        """Arbitrary payloads either decode or raise SmpDecodeError."""
        try:
            smp.StateAssembler().feed(data)
        except smp.SmpDecodeError:
            pass

    def test_state_bits_and_units(self) -> None:
        """Wire mdeg convert to radians at the edge; the state byte decodes by bit."""
        s = smp.StateSample(90_000, -45_000, smp.StateBit.REFERENCED | smp.StateBit.BRAKE, 8)
        assert math.isclose(s.position_rad, math.pi / 2)
        assert math.isclose(s.velocity_rad_s, -math.pi / 4)
        assert smp.StateBit.BRAKE in smp.StateBit(s.state)


class TestNamesAndReplies:
    def test_error_names(self) -> None:
        """Codes map to the names used in fault strings; unknown codes keep their value."""
        assert ("TOO_FAST", "SOFT_HIGH", "ERROR_0x42") == (
            smp.error_name(0xE4), smp.error_name(0xD6), smp.error_name(0x42))
        assert 0xE4 in smp.RECOVERABLE and 0xDE not in smp.RECOVERABLE

    def test_ok_and_failure(self) -> None:
        """OK replies echo the command with "OK"; D-Len 2 replies are failures."""
        assert smp.is_ok(smp.encode_ok(Cmd.CMD_ACK), Cmd.CMD_ACK)
        assert smp.is_failure(smp.encode_failure(Cmd.MOVE_VEL, 0xE4))
        assert not smp.is_failure(smp.encode_error(Cmd.CMD_ERROR, 0xE4))

    @given(st.floats(-50, 50))
    def test_rad_to_mdeg_truncates_toward_zero(self, v: float) -> None:
        """|wire| never exceeds |value|, so a velocity at v_max is never rounded above it."""
        m = smp.rad_to_mdeg(v)
        assert abs(m * smp.RAD_PER_MDEG) <= abs(v) + 1e-12
        assert abs(m * smp.RAD_PER_MDEG - v) < smp.RAD_PER_MDEG * 1.0001
