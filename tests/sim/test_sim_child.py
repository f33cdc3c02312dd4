"""In-process units of the simulator child machinery: the value codec, the RPC dispatcher,
endpoint resolution against a rig or an endpoint map, and ``SimRig(can_dir=...)``."""

from __future__ import annotations

import inspect
import json
import os
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np
import pytest

from teleopd.core.errors import ConfigError
from teleopd.sim.child import RpcServer, bind_methods, from_json, to_json
from teleopd.sim.devices.arduino import ArduinoSimulator
from teleopd.sim.devices.ftm115 import Ftm115Simulator
from teleopd.sim.devices.powerball_smp import PowerballSimulator
from teleopd.sim.model import RigModel
from teleopd.sim.process import DEVICE_METHODS, MODEL_METHODS, check_run_dir
from teleopd.sim.rig import SIMULATORS, SimConfig, SimDeviceConfig, SimRig, resolve_options


@dataclass(frozen=True)
class _Rec:
    a: int
    b: tuple[float, ...]


class _Pair(NamedTuple):
    x: int
    y: str


class _Target:
    def __init__(self) -> None:
        self.seen: list[Any] = []

    def echo(self, *args: Any, **kwargs: Any) -> Any:
        self.seen.append((args, kwargs))
        return {"args": args, "kwargs": kwargs}

    def boom(self) -> None:
        raise KeyError("no such joint")

    def _secret(self) -> str:
        return "hidden"


class TestCodec:
    def test_round_trip_of_tagged_values(self) -> None:
        """bytes, records, NamedTuples, int-keyed dicts and numpy survive JSON text."""
        value = {"raw": b"\x00\xffnoise\n", "rec": _Rec(1, (0.5, 2.0)), "pair": _Pair(3, "z"),
                 "errors": {1: "NO_ERROR", 3: "TOO_FAST"}, "arr": np.arange(3.0),
                 "n": np.int64(7), "nan": float("nan")}
        back = from_json(json.loads(json.dumps(to_json(value))))
        assert back["raw"] == b"\x00\xffnoise\n"
        assert isinstance(back["rec"], SimpleNamespace)
        assert back["rec"].a == 1 and back["rec"].b == [0.5, 2.0]
        assert back["pair"].x == 3 and back["pair"].y == "z"
        assert back["errors"] == {1: "NO_ERROR", 3: "TOO_FAST"}
        assert back["arr"] == [0.0, 1.0, 2.0] and back["n"] == 7
        assert back["nan"] != back["nan"]

    def test_model_snapshot_becomes_an_object(self) -> None:
        """A ModelSnapshot arrives with attribute access to every field."""
        snap = RigModel().snapshot()
        back = from_json(json.loads(json.dumps(to_json(snap))))
        assert back.brakes_on is True
        assert back.q == list(snap.q)
        assert back.temperature_c == pytest.approx(snap.temperature_c)

    def test_unknown_types_become_their_repr(self) -> None:
        """Something not JSON-able still answers (as its repr), the call is not lost."""
        assert from_json(to_json(object())).startswith("<object object")


class TestRpcServer:
    def _server(self) -> tuple[RpcServer, _Target]:
        t = _Target()
        return RpcServer({"t": bind_methods(t, ("echo", "boom"))}), t

    def _call(self, server: RpcServer, **req: Any) -> dict[str, Any]:
        line = server.handle_line(json.dumps(req).encode())
        assert line is not None and line.endswith(b"\n")
        reply: dict[str, Any] = json.loads(line)
        return reply

    def test_call_with_args_and_kwargs(self) -> None:
        """A request reaches the allowed method with decoded args; the id comes back."""
        server, t = self._server()
        reply = self._call(server, id=7, target="t", call="echo",
                           args=[1, to_json(b"ab")], kwargs={"on": True})
        assert reply["id"] == 7 and reply["ok"] is True
        assert t.seen == [((1, b"ab"), {"on": True})]

    def test_errors_are_replies(self) -> None:
        """Unknown target, unlisted or private method, a raising method, bad JSON: ok=false."""
        server, _ = self._server()
        assert "unknown target" in self._call(server, id=1, target="x", call="echo")["error"]
        for call in ("_secret", "seen", "__init__"):
            r = self._call(server, id=2, target="t", call=call)
            assert r["ok"] is False and "not callable over RPC" in r["error"], call
        r = self._call(server, id=3, target="t", call="boom")
        assert r["ok"] is False and r["error"].startswith("KeyError")
        bad = server.handle_line(b"{nope")
        assert bad is not None and json.loads(bad)["ok"] is False
        assert server.handle_line(b"   ") is None

    def test_bind_methods_refuses_private_names(self) -> None:
        """The allow-list cannot name a private method."""
        with pytest.raises(ValueError, match="public"):
            bind_methods(_Target(), ("_secret",))

    @pytest.mark.parametrize("kind", sorted(SIMULATORS))
    def test_allow_lists_name_public_methods(self, kind: str) -> None:
        """Every simulator kind has an allow-list of existing public methods (no lifecycle)."""
        cls = {"powerball-smp": PowerballSimulator, "ftm115": Ftm115Simulator,
               "arduino-ds18b20": ArduinoSimulator}[kind]
        names = DEVICE_METHODS[kind]
        assert "endpoint_info" in names and not {"start", "stop"} & set(names)
        for name in names:
            assert inspect.isfunction(inspect.getattr_static(cls, name)), (kind, name)
        for name in MODEL_METHODS:
            assert inspect.isfunction(inspect.getattr_static(RigModel, name)), name


class TestResolve:
    ENDPOINTS = {"arm": {"interface": "teleopd-unix", "channel": "/run/x/can/arm",
                         "endpoint": "/run/x/can/arm"},
                 "thermometer": {"port": "/dev/pts/9", "endpoint": "/dev/pts/9"}}

    def test_option_key_selects_the_endpoint_info_entry(self) -> None:
        """interface/channel/port take that entry; other keys the plain endpoint."""
        got = resolve_options({"interface": "sim:arm", "channel": "sim:arm",
                               "bus": "sim:arm", "port": "sim:thermometer",
                               "quiet_s": 0.1, "name": "plain"}, self.ENDPOINTS)
        assert got == {"interface": "teleopd-unix", "channel": "/run/x/can/arm",
                       "bus": "/run/x/can/arm", "port": "/dev/pts/9", "quiet_s": 0.1,
                       "name": "plain"}

    def test_nested_tables_and_arrays_use_the_innermost_key(self) -> None:
        """In a nested table the table key counts; array items take their array's key."""
        got = resolve_options({"link": {"interface": "sim:arm"},
                               "interface": ["sim:arm", "x"]}, self.ENDPOINTS)
        assert got == {"link": {"interface": "teleopd-unix"},
                       "interface": ["teleopd-unix", "x"]}

    def test_errors_name_the_option(self) -> None:
        """Unknown device, no rig, an info without a plain endpoint: ConfigError naming it."""
        with pytest.raises(ConfigError, match=r"option channel = 'sim:nope'.*running: arm"):
            resolve_options({"channel": "sim:nope"}, self.ENDPOINTS)
        with pytest.raises(ConfigError, match="no \\[sim\\] rig"):
            resolve_options({"channel": "sim:arm"}, None)
        with pytest.raises(ConfigError, match="reports no 'endpoint'"):
            resolve_options({"bus": "sim:arm"}, {"arm": {"channel": "c"}})

    def test_in_process_rig_resolves_to_virtual(self) -> None:
        """Against a SimRig without can_dir, interface = "sim:arm" is "virtual" (as today)."""
        rig = SimRig(SimConfig(devices={"arm": SimDeviceConfig(
            simulator="powerball-smp", options={"channel": "tsim-virtual-arm"})}))
        rig.start()
        try:
            got = resolve_options({"interface": "sim:arm", "channel": "sim:arm"}, rig)
            assert got == {"interface": "virtual", "channel": "tsim-virtual-arm"}
            assert rig.endpoint("arm") == "tsim-virtual-arm"
        finally:
            rig.stop()

    def test_can_dir_moves_can_simulators_to_teleopd_unix(self, run_dir: Path) -> None:
        """SimRig(can_dir): CAN simulators on teleopd-unix at can_dir/<device>; pty unchanged."""
        rig = SimRig(SimConfig(devices={
            "arm": SimDeviceConfig(simulator="powerball-smp",
                                   options={"interface": "virtual", "channel": "ignored"}),
            "thermometer": SimDeviceConfig(simulator="arduino-ds18b20")}), can_dir=run_dir)
        rig.start()
        try:
            eps = rig.endpoints()
            assert eps["arm"] == {"interface": "teleopd-unix", "channel": str(run_dir / "arm"),
                                  "endpoint": str(run_dir / "arm")}
            assert (run_dir / "arm").is_dir()
            assert any(p.suffix == ".sock" for p in (run_dir / "arm").iterdir())
            assert set(eps["thermometer"]) == {"port", "endpoint"}
            assert os.path.exists(eps["thermometer"]["port"])
        finally:
            rig.stop()
        assert not any(p.suffix == ".sock" for p in (run_dir / "arm").iterdir())

    def test_run_dir_too_long_is_refused(self) -> None:
        """A run directory whose bus socket paths would exceed sun_path: ConfigError."""
        cfg = SimConfig(devices={"arm": SimDeviceConfig(simulator="powerball-smp")})
        with pytest.raises(ConfigError, match="too long"):
            check_run_dir(cfg, Path("/tmp/" + "x" * 80))
        check_run_dir(cfg, Path("/tmp/short"))
