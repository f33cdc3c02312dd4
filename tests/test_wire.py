"""Wire payloads exchanged with the master: round trips and rejection at the edge."""

from __future__ import annotations

import math

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleopd.core.messages import Feedback
from teleopd.core.wire import (
    WIRE_VERSION,
    FeedbackWire,
    MasterStateWire,
    WireError,
    decode_feedback,
    decode_master_state,
    encode_feedback,
    encode_master_state,
    feedback_to_wire,
    master_state_from_wire,
)

JOINTS = (0.0, 0.55, 0.0, -1.35, 0.0, 1.24, 0.0)


def sample(**kw: object) -> MasterStateWire:
    fields: dict[str, object] = dict(version=WIRE_VERSION, seq=7, t_ns=123_456_789,
                                     position=(0.6, 0.0, 0.5), orientation=(0.0, 0.0, 1.0, 0.0),
                                     joints=JOINTS, deadman=True, gripper=1)
    fields.update(kw)
    return MasterStateWire(**fields)  # type: ignore[arg-type]


def raw(**kw: object) -> bytes:
    """msgpack of a plain map, so tests can send what a foreign client might."""
    fields = msgspec.structs.asdict(sample())
    fields.update(kw)
    return msgspec.msgpack.encode(fields)


class TestMasterState:
    def test_round_trip(self) -> None:
        """A valid sample decodes to an equal struct."""
        w = sample()
        assert w == decode_master_state(encode_master_state(w))

    def test_field_names_on_the_wire(self) -> None:
        """The payload is a msgpack map keyed by the documented names (language-neutral)."""
        keys = set(msgspec.msgpack.decode(encode_master_state(sample())))
        assert {"version", "seq", "t_ns", "position", "orientation", "joints", "deadman",
                "gripper", "master_id"} == keys

    def test_master_id_is_optional(self) -> None:
        """A version-1 master written before ``master_id`` decodes as anonymous (0)."""
        fields = msgspec.structs.asdict(sample())
        del fields["master_id"]
        assert decode_master_state(msgspec.msgpack.encode(fields)).master_id == 0

    def test_unknown_fields_are_ignored(self) -> None:
        """A newer master may add optional fields without breaking this daemon."""
        assert sample() == decode_master_state(raw(handle_force_n=3.5))

    @pytest.mark.parametrize("field,value", [("position", (math.nan, 0.0, 0.5)),
                                             ("joints", (0.0, math.inf, 0, 0, 0, 0, 0)),
                                             ("orientation", (math.nan, 0.0, 1.0, 0.0))])
    def test_non_finite_is_rejected(self, field: str, value: tuple[float, ...]) -> None:
        """NaN/inf anywhere is refused with reason 'nonfinite'."""
        with pytest.raises(WireError) as err:
            decode_master_state(raw(**{field: value}))
        assert "nonfinite" == err.value.reason

    def test_wrong_version_is_named(self) -> None:
        """A version-2 payload, even with a different shape, is reported as a version error."""
        with pytest.raises(WireError) as err:
            decode_master_state(msgspec.msgpack.encode({"version": 2, "pose": [1, 2, 3]}))
        assert "version" == err.value.reason
        with pytest.raises(WireError) as err:
            decode_master_state(raw(version=0))
        assert "version" == err.value.reason

    @pytest.mark.parametrize("kw", [{"gripper": 2}, {"seq": -1}, {"position": (6.0, 0.0, 0.0)},
                                    {"joints": (7.0, 0, 0, 0, 0, 0, 0)},
                                    {"orientation": (0.5, 0.0, 0.5, 0.0)}])
    def test_out_of_range_is_rejected(self, kw: dict[str, object]) -> None:
        """Values no iiwa can produce are refused with reason 'range'."""
        with pytest.raises(WireError) as err:
            decode_master_state(raw(**kw))
        assert "range" == err.value.reason

    @pytest.mark.parametrize("data", [b"", b"\xc1", b"garbage", msgspec.msgpack.encode([1, 2])])
    def test_malformed_is_rejected(self, data: bytes) -> None:
        """Bytes that are not a master-state map are refused with reason 'malformed'."""
        with pytest.raises(WireError) as err:
            decode_master_state(data)
        assert "malformed" == err.value.reason

    def test_wrong_joint_count_is_malformed(self) -> None:
        """Six joints instead of seven is a schema error, not silently padded."""
        with pytest.raises(WireError) as err:
            decode_master_state(raw(joints=(0.0,) * 6))
        assert "malformed" == err.value.reason

    def test_quaternion_is_normalised(self) -> None:
        """A quaternion off by < 1 % is accepted and normalised."""
        w = decode_master_state(raw(orientation=(0.0, 0.0, 1.005, 0.0)))
        assert pytest.approx(1.0, abs=1e-12) == math.hypot(*w.orientation)

    @settings(max_examples=300, deadline=None)
    @given(st.binary(max_size=200))
    def test_any_bytes_decode_or_raise_wire_error(self, data: bytes) -> None:
        """Fuzz: arbitrary bytes never raise anything but WireError."""
        try:
            decode_master_state(data)
        except WireError as exc:
            assert exc.reason in {"malformed", "version", "nonfinite", "range"}

    @settings(max_examples=200, deadline=None)
    @given(pos=st.tuples(*[st.floats(-2.0, 2.0)] * 3),
           joints=st.tuples(*[st.floats(-3.0, 3.0)] * 7), seq=st.integers(0, 2**63 - 1),
           deadman=st.booleans(), gripper=st.sampled_from([-1, 0, 1]))
    def test_round_trip_property(self, pos: tuple[float, float, float],
                                 joints: tuple[float, ...], seq: int, deadman: bool,
                                 gripper: int) -> None:
        """Every in-range sample survives encode/decode unchanged."""
        w = sample(position=pos, joints=joints, seq=seq, deadman=deadman, gripper=gripper)
        assert w == decode_master_state(encode_master_state(w))

    def test_restamp_keeps_master_stamp(self) -> None:
        """The internal message carries the local receive stamp and the master's own stamp."""
        m = master_state_from_wire(sample(), t_ns=42, seq=3)
        assert (42, 3, 7, 123_456_789) == (m.t_ns, m.seq, m.master_seq, m.master_t_ns)
        assert JOINTS == m.joints and m.deadman and 1 == m.gripper


def feedback(**kw: object) -> Feedback:
    fields: dict[str, object] = dict(t_ns=1, seq=0, stiffness=(825.0, 790.0, 890.0, 5.0, 11.0, 14.0),
                                     offset=(0.0, 0.0, -0.01, 0.0, 0.0, 0.0), mode="contact",
                                     echo_seq=9, echo_t_ns=99)
    fields.update(kw)
    return Feedback(**fields)  # type: ignore[arg-type]


class TestFeedback:
    def test_round_trip(self) -> None:
        """Feedback survives the wire with its echo fields."""
        w = feedback_to_wire(feedback(), seq=5, t_ns=1000)
        back = decode_feedback(encode_feedback(w))
        assert w == back
        assert (5, 9, 99, "contact") == (back.seq, back.echo_seq, back.echo_t_ns, back.mode)

    @pytest.mark.parametrize("kw", [{"stiffness": (math.nan, 0, 0, 0, 0, 0)},
                                    {"offset": (0, 0, math.inf, 0, 0, 0)},
                                    {"stiffness": (-1.0, 0, 0, 0, 0, 0)},
                                    {"mode": "turbo"}])
    def test_bad_feedback_is_never_encoded(self, kw: dict[str, object]) -> None:
        """NaN, negative stiffness or an unknown mode is refused before it reaches the master."""
        with pytest.raises(WireError):
            feedback_to_wire(feedback(**kw), seq=0, t_ns=0)

    def test_decode_rejects_nan(self) -> None:
        """The master side refuses non-finite springs too."""
        fields = msgspec.structs.asdict(feedback_to_wire(feedback(), seq=0, t_ns=0))
        fields["stiffness"] = [math.nan] * 6
        with pytest.raises(WireError) as err:
            decode_feedback(msgspec.msgpack.encode(fields))
        assert "nonfinite" == err.value.reason

    def test_decode_rejects_unknown_mode(self) -> None:
        """An unknown mode string is a range error on the master side."""
        fields = msgspec.structs.asdict(feedback_to_wire(feedback(), seq=0, t_ns=0))
        fields["mode"] = "turbo"
        with pytest.raises(WireError) as err:
            decode_feedback(msgspec.msgpack.encode(fields))
        assert "range" == err.value.reason

    def test_is_feedback_wire(self) -> None:
        """feedback_to_wire stamps the current wire version."""
        assert isinstance(feedback_to_wire(feedback(), seq=0, t_ns=0), FeedbackWire)
        assert WIRE_VERSION == feedback_to_wire(feedback(), seq=0, t_ns=0).version
