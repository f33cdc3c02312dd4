"""Pure FTM115 / ATI CAN-OEM frame codec (protocols.md §5)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from teleopd.drivers.ftm115 import codec

int16 = st.integers(min_value=-32768, max_value=32767)
gauges6 = st.tuples(int16, int16, int16, int16, int16, int16)


class TestIds:
    def test_ids_at_crf_base(self) -> None:
        """Base 0x20 gives the CRF IDs 0x200 (READ_SG) .. 0x20F (firmware)."""
        assert 0x200 == codec.can_id(0x20, codec.Opcode.READ_SG)
        assert 0x206 == codec.can_id(0x20, codec.Opcode.SET_ACTIVE_CALIBRATION)
        assert 0x20F == codec.can_id(0x20, codec.Opcode.READ_FIRMWARE)

    def test_base_id_is_seven_bits(self) -> None:
        """A base above 0x7F would not fit an 11-bit ID and is refused."""
        with pytest.raises(ValueError):
            codec.can_id(0x80, 0)

    @given(st.integers(0, 0x7F), st.integers(0, 0xF))
    def test_opcode_round_trip(self, base: int, op: int) -> None:
        """opcode_of inverts can_id and rejects the neighbouring base."""
        cid = codec.can_id(base, op)
        assert op == codec.opcode_of(base, cid)
        assert codec.opcode_of((base + 1) & 0x7F, cid) is None


class TestGauges:
    @given(st.integers(0, 0xFFFF), gauges6)
    def test_round_trip(self, status: int, g: tuple[int, ...]) -> None:
        """Two frames carry status and SG0..SG5 exactly (first: 0,2,4; second: 1,3,5)."""
        first, second = codec.encode_gauges(status, g)
        assert (8, 6) == (len(first), len(second))
        st_, a = codec.decode_sg_first(first)
        b = codec.decode_sg_second(second)
        assert status == st_
        assert tuple(g) == codec.merge_gauges(a, b)

    def test_big_endian_layout(self) -> None:
        """Bytes 0-1 status, then SG0, SG2, SG4 as big-endian int16."""
        first, second = codec.encode_gauges(0x8001, (1, 2, -1, 4, 256, 6))
        assert bytes.fromhex("8001 0001 ffff 0100".replace(" ", "")) == first
        assert bytes.fromhex("0002 0004 0006".replace(" ", "")) == second

    @pytest.mark.parametrize("n", [0, 2, 7, 9])
    def test_wrong_length_first(self, n: int) -> None:
        """A first reply that is not 8 bytes is a FrameError, not an exception of another type."""
        with pytest.raises(codec.FrameError):
            codec.decode_sg_first(bytes(n))

    @pytest.mark.parametrize("n", [0, 5, 8])
    def test_wrong_length_second(self, n: int) -> None:
        """A second reply that is not 6 bytes is a FrameError."""
        with pytest.raises(codec.FrameError):
            codec.decode_sg_second(bytes(n))

    def test_saturation_rails(self) -> None:
        """Either int16 rail marks the sample saturated; one count inside does not."""
        assert codec.is_saturated((0, 0, 32767, 0, 0, 0))
        assert codec.is_saturated((0, -32768, 0, 0, 0, 0))
        assert not codec.is_saturated((32766, -32767, 0, 0, 0, 0))

    def test_clamp(self) -> None:
        """Values beyond the ADC range clamp to the rails; NaN saturates."""
        assert 32767 == codec.clamp_int16(1e9)
        assert -32768 == codec.clamp_int16(-40000.2)
        assert 12 == codec.clamp_int16(11.6)
        assert 32767 == codec.clamp_int16(math.nan)


class TestMatrix:
    @given(st.lists(st.floats(-1e7, 1e7, allow_nan=False, width=32), min_size=6, max_size=6))
    def test_row_round_trip(self, row: list[float]) -> None:
        """float32 coefficients survive the three frames bit-exactly."""
        parts = codec.encode_matrix_row(row)
        back = [c for p in parts for c in codec.decode_matrix_part(p)]
        assert row == back

    def test_non_finite_coefficient_rejected(self) -> None:
        """A NaN coefficient (erased EEPROM) is a FrameError."""
        with pytest.raises(codec.FrameError):
            codec.decode_matrix_part(struct.pack(">ff", 1.0, math.nan))

    def test_scaled_matrix(self) -> None:
        """Rows Fx..Fz divide by counts/force, Tx..Tz by counts/torque, times the unit factor."""
        raw = [[float(10 * i + j) for j in range(6)] for i in range(6)]
        m = codec.scaled_matrix(raw, 1e6, 2e6, n_per_force_unit=4.0, nm_per_torque_unit=0.5)
        assert pytest.approx(12 * 4.0 / 1e6) == m[1][2]
        assert pytest.approx(53 * 0.5 / 2e6) == m[5][3]

    @given(gauges6)
    def test_scaled_matrix_matches_protocol_formula(self, g: tuple[int, ...]) -> None:
        """scaled·g equals M·g / counts-per-unit (protocols.md §5.4)."""
        rng = np.random.default_rng(1)
        raw = rng.uniform(-5000, 5000, (6, 6))
        m = np.array(codec.scaled_matrix(raw.tolist(), 1e6, 1e6))
        expect = raw @ np.array(g, dtype=float) / 1e6
        np.testing.assert_allclose(m @ np.array(g, dtype=float), expect, rtol=1e-12, atol=1e-12)


class TestOtherReplies:
    def test_counts_per_unit(self) -> None:
        """Two big-endian u32; zero is refused (it would divide by zero)."""
        assert (1_000_000, 250) == codec.decode_counts_per_unit(
            codec.encode_counts_per_unit(1_000_000, 250))
        with pytest.raises(codec.FrameError):
            codec.decode_counts_per_unit(codec.encode_counts_per_unit(0, 1))

    def test_unit_codes(self) -> None:
        """N / N·m map to 1.0; lbf / lbf·in to their SI factors; unknown codes are refused."""
        assert (1.0, 1.0) == codec.decode_unit_codes(codec.encode_unit_codes(2, 3))
        f, t = codec.decode_unit_codes(codec.encode_unit_codes(1, 1))
        assert pytest.approx(4.4482216) == f
        assert pytest.approx(0.1129848) == t
        with pytest.raises(codec.FrameError):
            codec.decode_unit_codes(b"\x07\x03")

    def test_serial_and_firmware(self) -> None:
        """Serial is 8 ASCII characters; firmware is major, minor, build (u16 BE)."""
        assert "FT1234" == codec.decode_serial(codec.encode_serial("FT1234"))
        assert (2, 5, 513) == codec.decode_firmware(codec.encode_firmware(2, 5, 513))

    def test_status_names(self) -> None:
        """Set bits are named; the names are stable fault suffixes."""
        assert ("bad_calibration", "any_error") == codec.status_names(0x8040)
        assert () == codec.status_names(0)
