"""Line protocol of the Arduino DS18B20 link (docs/thermometer.md)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from teleopd.drivers.arduino_ds18b20 import line


class TestCrc8:
    def test_datasheet_scratchpad_vector(self) -> None:
        """Scratchpad 6D 01 4B 46 7F FF 0C 10 has CRC 0x68 (protocols.md §7.2)."""
        assert 0x68 == line.crc8_maxim(bytes.fromhex("6D014B467FFF0C10"))

    def test_rom_vector(self) -> None:
        """ROM 28 FF 40 33 72 16 04 has CRC 0xE6."""
        assert 0xE6 == line.crc8_maxim(bytes.fromhex("28FF4033721604"))

    @given(st.binary(min_size=1, max_size=32))
    def test_appending_crc_gives_zero(self, data: bytes) -> None:
        """The 1-wire property: CRC over data + its CRC byte is 0 (how the ROM check works)."""
        assert 0 == line.crc8_maxim(data + bytes((line.crc8_maxim(data),)))

    def test_scratchpad_temperature(self) -> None:
        """The vector's register 0x016D is 22.8125 °C at 1/16 °C per count."""
        assert 22.8125 == line.TempLine(0, 0x016D, line.LineStatus.OK).celsius


class TestEncodeDecode:
    def test_documented_example(self) -> None:
        """The example line of docs/thermometer.md decodes as documented."""
        assert b"$T,42,389,0*54\n" == line.encode_temp(42, 389, line.LineStatus.OK)
        rec = line.decode_line(b"$T,42,389,0*54")
        assert line.TempLine(42, 389, line.LineStatus.OK) == rec

    @given(st.integers(0, 0xFFFF), st.integers(-32768, 32767), st.sampled_from(line.LineStatus))
    def test_round_trip(self, seq: int, raw: int, status: line.LineStatus) -> None:
        """Every field value survives encode/decode, with or without Arduino's \\r."""
        data = line.encode_temp(seq, raw, status)
        assert data.endswith(b"\n") and len(data) <= line.MAX_LINE
        assert line.TempLine(seq, raw, status) == line.decode_line(data[:-1])
        assert line.TempLine(seq, raw, status) == line.decode_line(data[:-1] + b"\r")

    def test_banner(self) -> None:
        """The boot banner carries firmware, resolution and sensor count."""
        rec = line.decode_line(line.encode_banner("1.2.3", 12, 1).rstrip(b"\n"))
        assert line.Banner("1.2.3", 12, 1) == rec

    def test_sentinels(self) -> None:
        """85 °C power-on and −127 °C disconnected registers have the documented values."""
        assert 85.0 == line.RAW_POWER_ON * line.RESOLUTION_C
        assert -127.0 == line.RAW_DISCONNECTED * line.RESOLUTION_C

    def test_quantise(self) -> None:
        """Temperatures quantise to the nearest 0.0625 °C step."""
        assert 389 == line.quantise(24.31)
        assert 24.3125 == line.quantise(24.31) * line.RESOLUTION_C


class TestBadInput:
    @pytest.mark.parametrize("raw", [b"", b"hello", b"T,1,2,0*00", b"$T,1,2,0", b"\xff\xfe\x00*12",
                                     b"$" + b"9" * 60 + b"*00"])
    def test_garbage(self, raw: bytes) -> None:
        """Anything not shaped like a line is kind 'garbage'."""
        with pytest.raises(line.LineError) as exc:
            line.decode_line(raw)
        assert "garbage" == exc.value.kind

    def test_checksum(self) -> None:
        """One flipped digit breaks the CRC: kind 'checksum'."""
        with pytest.raises(line.LineError) as exc:
            line.decode_line(b"$T,42,388,0*54")
        assert "checksum" == exc.value.kind

    @pytest.mark.parametrize("body", ["T,70000,1,0", "T,1,2,9", "T,1,x,0", "X,1,2,3", "T,1,2"])
    def test_bad_fields_with_valid_crc(self, body: str) -> None:
        """A correctly checksummed line with bad fields is garbage, never an unhandled error."""
        raw = body.encode()
        data = b"$" + raw + b"*" + f"{line.crc8_maxim(raw):02X}".encode()
        with pytest.raises(line.LineError) as exc:
            line.decode_line(data)
        assert "garbage" == exc.value.kind

    @given(st.binary(max_size=64))
    def test_fuzz_never_raises_other(self, data: bytes) -> None:
        """Random bytes either decode or raise LineError: nothing else escapes."""
        try:
            line.decode_line(data)
        except line.LineError as exc:
            assert exc.kind in ("garbage", "checksum")
