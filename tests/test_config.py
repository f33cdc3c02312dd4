"""Configuration files shipped with teleopd validate; errors name key, value and reason."""

from __future__ import annotations

from pathlib import Path

import pytest

from teleopd.app import config
from teleopd.core.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


class TestShippedConfigs:
    def test_packaged_sim_default_valid(self) -> None:
        """The packaged simulated rig validates and uses loopback zenoh without scouting."""
        c = config.load_default_sim()
        z = c.root.zenoh
        assert all("127.0.0.1" in e for e in (*z.listen, *z.connect))
        assert z.multicast_scouting is False
        assert c.root.sim is not None and c.root.sim.operator.enabled

    def test_real_rig_example_valid(self) -> None:
        """etc/teleopd.toml validates (structure and driver options; no device is opened)."""
        c = config.load(ROOT / "etc" / "teleopd.toml")
        assert c.root.sim is None
        assert c.root.arm.options["channel"] == "can0"
        assert c.root.ft is not None and c.root.ft.options["bitrate"] == 250000
        assert c.root.zenoh.multicast_scouting is False


def _with(path: str, value: object) -> dict[str, object]:
    """The packaged config as a dict with one dotted key set."""
    import tomllib

    data = tomllib.loads(config.default_sim_text())
    node = data
    *parents, leaf = path.split(".")
    for p in parents:
        node = node.setdefault(p, {})
    node[leaf] = value
    return data


class TestErrors:
    @pytest.mark.parametrize(("path", "value", "expected"), [
        ("rates.ft_hz", 5000, "rates.ft_hz = 5000"),
        ("control.law", "magic", "control.law = 'magic'"),
        ("kinematics.limit_margin_rad", "wide", "kinematics.limit_margin_rad = 'wide'"),
        ("zenoh.listen", ["udp/224.0.0.224:7446"], "zenoh.listen"),
        ("supervision.policy", "ignore", "supervision.policy = 'ignore'"),
        ("bogus_key", 1, "bogus_key = 1"),
        ("arm.options.bitrate", "fast", "arm.options.bitrate = 'fast'"),
        ("sim.model.tool_mass_kg", -1, "sim.model.tool_mass_kg = -1"),
    ])
    def test_error_names_key_and_value(self, path: str, value: object, expected: str) -> None:
        """A bad value anywhere is reported with its dotted key path and the value."""
        with pytest.raises(ConfigError) as exc:
            config.validate(_with(path, value), "t.toml")
        assert expected in str(exc.value)
        assert str(exc.value).startswith("t.toml: ")

    def test_missing_section_key(self) -> None:
        """A missing required key is reported as missing."""
        with pytest.raises(ConfigError) as exc:
            config.loads('[master]\ndriver = "zenoh-master"\n', "t.toml")
        assert "arm = (missing)" in str(exc.value)


class TestRealRigGuards:
    @pytest.mark.parametrize("path", ["ft_pipeline.calibrate_if_missing", "safety.auto_enable"])
    def test_unattended_motion_only_on_the_simulated_rig(self, path: str) -> None:
        """Options that move or arm the rig without an operator are refused without [sim]."""
        import tomllib

        data = tomllib.loads((ROOT / "etc" / "teleopd.toml").read_text())
        section, key = path.split(".")
        data.setdefault(section, {})[key] = True
        with pytest.raises(ConfigError) as exc:
            config.validate(data, "rig.toml")
        assert path in str(exc.value) and "simulated rig" in str(exc.value)


class TestTypedSections:
    def test_sections_are_their_stage_models(self) -> None:
        """Each section is the typed model of the code that uses it (no string table, no Any)."""
        from teleopd.pipeline.ft.stage import FtPipelineConfig
        from teleopd.pipeline.kinematics.powerball import KinematicsConfig

        root = config.load_default_sim().root
        assert isinstance(root.kinematics, KinematicsConfig)
        assert isinstance(root.ft_pipeline, FtPipelineConfig)

    def test_control_rate_has_one_source(self) -> None:
        """control.rate_hz is refused: the controller runs at rates.arm_hz, derived at build."""
        import tomllib

        data = tomllib.loads(config.default_sim_text())
        data.setdefault("control", {})["rate_hz"] = 100.0
        with pytest.raises(ConfigError) as exc:
            config.validate(data, "t.toml")
        assert "rates.arm_hz" in str(exc.value)
        root = config.load_default_sim().root
        assert root.control_at_rate().rate_hz == root.rates.arm_hz

    def test_kalman_rate_is_not_configurable(self) -> None:
        """The Kalman filter's rate comes from rates.ft_hz; the old key gets a clear error."""
        text = config.default_sim_text() + "\n[ft_pipeline.kalman]\nsample_rate_hz = 600.0\n"
        with pytest.raises(ConfigError) as exc:
            config.loads(text, "t.toml")
        assert "sample_rate_hz" in str(exc.value)

    def test_unknown_driver_names_the_key(self) -> None:
        """An unknown driver names the config key, the value and the installed drivers."""
        text = config.default_sim_text().replace('driver = "schunk-powerball-smp"',
                                                 'driver = "schunk-powerball-smpx"', 1)
        with pytest.raises(ConfigError) as exc:
            config.loads(text, "t.toml")
        msg = str(exc.value)
        assert "arm.driver = 'schunk-powerball-smpx'" in msg and "schunk-powerball-smp" in msg


def test_tick_phases_keep_the_loop_tasks_apart() -> None:
    """Default rates: the F/T ticks fall 1 ms from every arm tick, thermometer and status 0.5 ms
    from both (each phase within its own period)."""
    from teleopd.app.config import RatesConfig
    r = RatesConfig()
    ph = r.phases_s()
    periods = {"arm_control": 1 / r.arm_hz, "ft": 1 / r.ft_hz, "thermometer": 1 / r.thermometer_hz,
               "status": 0.25}
    slots = {n: {round((ph[n] + k * periods[n]) * 1e6) for k in range(round(0.5 / periods[n]))}
             for n in ph}
    assert all(0 <= ph[n] < periods[n] for n in ph)

    def gap(a: str, b: str) -> int:
        return min(abs(x - y) for x in slots[a] for y in slots[b])
    assert gap("arm_control", "ft") == 1000
    assert min(gap("thermometer", "arm_control"), gap("thermometer", "ft")) >= 500
    assert min(gap("status", "arm_control"), gap("status", "ft")) >= 500
