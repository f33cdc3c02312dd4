"""
Versioned, language-neutral payloads exchanged with the master over zenoh (docs/wire.md).

Payloads are msgpack maps with the field names below, so a C++/Java client on the KUKA side can
produce them without this code.  Everything is decoded *and validated* here, at the edge:
malformed bytes, an unknown major version, non-finite numbers or out-of-range values raise
``WireError`` (with a short ``reason`` for counters) and never reach the control loop.

Additive changes (a new optional field) keep ``version``; anything else bumps it.  Unknown
fields are ignored so a newer master can talk to an older daemon.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import msgspec

from teleopd.core.messages import Feedback, MasterState, Vec3, vec6

WIRE_VERSION = 1

_F = float   # finiteness and ranges are checked after decoding (reason "nonfinite"/"range")
_I64 = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]

MAX_POSITION_M = 5.0          # an iiwa 14 reaches 0.82 m: beyond 5 m is not a pose
QUAT_NORM_TOLERANCE = 1e-2    # |q| within 1 ± 1 %; normalised on decode
MAX_JOINT_RAD = 2 * math.pi   # iiwa joints are within ±175°: beyond 2π is corrupt
FEEDBACK_MODES = ("free", "contact", "hold", "off")
FeedbackMode = Literal["free", "contact", "hold", "off"]


def _mode(m: str) -> FeedbackMode:
    """A checked feedback mode (the caller has verified membership in FEEDBACK_MODES)."""
    if m == "contact":
        return "contact"
    if m == "hold":
        return "hold"
    if m == "off":
        return "off"
    return "free"


class WireError(ValueError):
    """A payload was rejected; ``reason`` is one of malformed, version, nonfinite, range."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class MasterStateWire(msgspec.Struct, frozen=True, kw_only=True):
    """
    One master sample, ``<prefix>/master/state``; units SI, frame MASTER_BASE (KUKA base).

    ``seq`` and ``t_ns`` are the master's own counter and clock; the daemon echoes them in
    feedback so the master can measure the round trip.
    """

    version: int
    seq: _I64                                    # master sample counter, +1 per sample
    t_ns: _I64                                   # master send stamp, its monotonic clock, ns
    position: tuple[_F, _F, _F]                  # m, end effector in MASTER_BASE
    orientation: tuple[_F, _F, _F, _F]           # unit quaternion (w, x, y, z)
    joints: tuple[_F, _F, _F, _F, _F, _F, _F]    # rad, iiwa joints 1..7
    deadman: bool                                # handle held (thesis 4.4)
    gripper: Annotated[int, msgspec.Meta(ge=-1, le=1)] = 0   # ring: -1 close, 0 hold, +1 open
    # the master's identity, random per master start (0 / absent: anonymous): the daemon binds
    # to one master while engaged and drops, counts and names samples from any other
    master_id: _I64 = 0


class FeedbackWire(msgspec.Struct, frozen=True, kw_only=True):
    """
    Force feedback springs, ``<prefix>/master/feedback`` (thesis 4.2.3, 4.3.1).

    ``stiffness``/``offset`` order: x, y, z (N/m, m) along MASTER_BASE axes, then torsion about
    x, y, z (N·m/rad, rad).  ``echo_*`` carry the newest master sample the daemon had seen.
    """

    version: int
    seq: _I64                                    # daemon feedback counter
    t_ns: _I64                                   # daemon send stamp, its monotonic clock, ns
    stiffness: tuple[_F, _F, _F, _F, _F, _F]
    offset: tuple[_F, _F, _F, _F, _F, _F]
    mode: Literal["free", "contact", "hold", "off"] = "free"
    echo_seq: _I64 = 0
    echo_t_ns: _I64 = 0
    # acquisition stamp of the F/T sample these springs were computed from (the daemon's
    # monotonic clock, ns; 0 when there was none): how old the force is, for a master that
    # keeps the coupling passive under delay, and for bench/bench_latency.py
    wrench_t_ns: _I64 = 0
    # "hold": the absolute set-point of the stiff hold spring, the handle's pose at release
    hold_position: tuple[_F, _F, _F] | None = None
    hold_orientation: tuple[_F, _F, _F, _F] | None = None
    # joint springs on the 7 iiwa joints (virtual walls, the joint-3 lock): N·m/rad, rad
    joint_stiffness: tuple[_F, _F, _F, _F, _F, _F, _F] = (0.0,) * 7
    joint_setpoint: tuple[_F, _F, _F, _F, _F, _F, _F] = (0.0,) * 7
    contact_n: _F = 0.0                          # |F| of the slave's contact force, N
    notice: Annotated[str, msgspec.Meta(max_length=32)] = ""   # why the hand is pushed


_enc = msgspec.msgpack.Encoder()
_dec_master = msgspec.msgpack.Decoder(MasterStateWire)
_dec_feedback = msgspec.msgpack.Decoder(FeedbackWire)


class _Versioned(msgspec.Struct):
    version: int


_dec_version = msgspec.msgpack.Decoder(_Versioned)


MAX_PAYLOAD_BYTES = 4096
"""A master sample is ~150 bytes; anything far larger is refused before decoding."""


def _decode(decoder: msgspec.msgpack.Decoder, data: bytes, what: str) -> Any:
    if len(data) > MAX_PAYLOAD_BYTES:
        raise WireError("malformed", f"{what}: {len(data)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        return _decode_inner(decoder, data, what)
    except WireError:
        raise
    except Exception as exc:  # noqa: BLE001 - e.g. RecursionError on hostile nesting
        raise WireError("malformed", f"{what}: {type(exc).__name__}") from exc


def _decode_inner(decoder: msgspec.msgpack.Decoder, data: bytes, what: str) -> Any:
    try:
        return decoder.decode(data)
    except msgspec.ValidationError as exc:
        try:  # a payload of another version fails validation: say so rather than "malformed"
            _check_version(_dec_version.decode(data).version, what)
        except msgspec.DecodeError:
            pass
        text = str(exc)
        reason = "range" if ("Expected `int` >=" in text or "Expected `int` <=" in text
                             or "Invalid enum value" in text) else "malformed"
        raise WireError(reason, f"{what}: {text}") from exc
    except msgspec.DecodeError as exc:
        raise WireError("malformed", f"{what}: {exc}") from exc


def _check_version(version: int, what: str) -> None:
    if version != WIRE_VERSION:
        raise WireError("version", f"{what}: version {version}, this daemon speaks {WIRE_VERSION}")


def _check_finite(values: tuple[float, ...], what: str) -> None:
    if not all(math.isfinite(v) for v in values):
        raise WireError("nonfinite", f"{what}: NaN or infinite value")


def encode_master_state(msg: MasterStateWire) -> bytes:
    """msgpack bytes for ``<prefix>/master/state``."""
    return _enc.encode(msg)


def decode_master_state(data: bytes) -> MasterStateWire:
    """
    Decode and validate a master sample; the quaternion comes back normalised.

    Raises:
        WireError: malformed bytes, wrong version, NaN/inf, or values out of range.
    """
    w: MasterStateWire = _decode(_dec_master, data, "master state")
    _check_version(w.version, "master state")
    _check_finite((*w.position, *w.orientation, *w.joints), "master state")
    if max(abs(v) for v in w.position) > MAX_POSITION_M:
        raise WireError("range", f"master state: position {w.position} beyond {MAX_POSITION_M} m")
    if max(abs(v) for v in w.joints) > MAX_JOINT_RAD:
        raise WireError("range", "master state: joint beyond 2π rad")
    norm = math.sqrt(sum(v * v for v in w.orientation))
    if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
        raise WireError("range", f"master state: quaternion norm {norm:.4f} is not 1")
    if norm != 1.0:
        w = msgspec.structs.replace(w, orientation=tuple(v / norm for v in w.orientation))
    return w


def master_state_from_wire(w: MasterStateWire, *, t_ns: int, seq: int) -> MasterState:
    """Internal message, restamped with the local receive time; the master's stamp is kept."""
    return MasterState(t_ns=t_ns, seq=seq, position=w.position, orientation=w.orientation,
                       joints=w.joints, deadman=w.deadman, gripper=w.gripper,
                       master_seq=w.seq, master_t_ns=w.t_ns, master_id=w.master_id)


def feedback_to_wire(fb: Feedback, *, seq: int, t_ns: int) -> FeedbackWire:
    """
    Wire form of a feedback message; refuses NaN/inf and unknown modes (never sent to a master).

    Raises:
        WireError: non-finite or negative stiffness, non-finite set-points, an unknown mode,
            or "hold" without its set-point.
    """
    _check_feedback_values(fb.stiffness, fb.offset, fb.joint_stiffness, fb.joint_setpoint,
                           fb.hold_position, fb.hold_orientation, fb.contact_n)
    if fb.mode not in FEEDBACK_MODES:
        raise WireError("range", f"feedback: mode {fb.mode!r} not in {FEEDBACK_MODES}")
    if fb.mode == "hold" and (fb.hold_position is None or fb.hold_orientation is None):
        raise WireError("range", "feedback: hold without its set-point")
    return FeedbackWire(version=WIRE_VERSION, seq=seq, t_ns=t_ns, stiffness=vec6(fb.stiffness),
                        offset=vec6(fb.offset), mode=_mode(fb.mode),
                        echo_seq=max(0, fb.echo_seq), echo_t_ns=max(0, fb.echo_t_ns),
                        wrench_t_ns=max(0, fb.wrench_t_ns), hold_position=fb.hold_position,
                        hold_orientation=fb.hold_orientation,
                        joint_stiffness=fb.joint_stiffness, joint_setpoint=fb.joint_setpoint,
                        contact_n=fb.contact_n, notice=fb.notice[:32])


def _check_feedback_values(stiffness: tuple[float, ...], offset: tuple[float, ...],
                           joint_k: tuple[float, ...], joint_sp: tuple[float, ...],
                           hold_p: tuple[float, ...] | None, hold_q: tuple[float, ...] | None,
                           contact_n: float) -> None:
    _check_finite((*stiffness, *offset, *joint_k, *joint_sp, *(hold_p or ()), *(hold_q or ()),
                   contact_n), "feedback")
    if min(stiffness) < 0.0 or min(joint_k) < 0.0:
        raise WireError("range", "feedback: negative stiffness")


def encode_feedback(msg: FeedbackWire) -> bytes:
    """msgpack bytes for ``<prefix>/master/feedback``."""
    return _enc.encode(msg)


def decode_feedback(data: bytes) -> FeedbackWire:
    """
    Decode and validate feedback (the master side, e.g. the simulated operator).

    Raises:
        WireError: malformed bytes, wrong version, NaN/inf or negative stiffness.
    """
    w: FeedbackWire = _decode(_dec_feedback, data, "feedback")
    _check_version(w.version, "feedback")
    _check_feedback_values(w.stiffness, w.offset, w.joint_stiffness, w.joint_setpoint,
                           w.hold_position, w.hold_orientation, w.contact_n)
    return w


__all__ = [
    "FEEDBACK_MODES", "WIRE_VERSION", "FeedbackWire", "MasterStateWire", "Vec3", "WireError",
    "decode_feedback", "decode_master_state", "encode_feedback", "encode_master_state",
    "feedback_to_wire", "master_state_from_wire",
]
