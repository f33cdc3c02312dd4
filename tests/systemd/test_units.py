"""The shipped systemd unit and networkd files: systemd-analyze verify and key directives."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2] / "systemd"
UNIT = ROOT / "teleopd.service"


def directives(path: Path) -> dict[tuple[str, str], list[str]]:
    """(section, key) -> values in order (systemd allows repeated keys)."""
    out: dict[tuple[str, str], list[str]] = {}
    section = ""
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if m := re.fullmatch(r"\[(\w+)\]", line):
            section = m.group(1)
            continue
        key, _, value = line.partition("=")
        out.setdefault((section, key.strip()), []).append(value.strip())
    return out


def one(d: dict[tuple[str, str], list[str]], section: str, key: str) -> str:
    values = d.get((section, key), [])
    assert 1 == len(values), f"[{section}] {key} expected once, got {values}"
    return values[0]


class TestVerify:
    @pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                        reason="systemd-analyze not installed (non-systemd host)")
    def test_systemd_analyze_verify(self, tmp_path: Path) -> None:
        """systemd-analyze verify finds no error in the unit.

        /usr/bin/teleopd is not installed on a development machine, so the check runs on a
        copy whose ExecStart names an existing executable; every other line is verified as
        shipped.  The User= need not exist: verify does not resolve users.
        """
        true = shutil.which("true")
        assert true is not None
        text = UNIT.read_text()
        assert text.count("\nExecStart=/usr/bin/teleopd run") == 1
        copy = tmp_path / "teleopd.service"
        copy.write_text(text.replace("ExecStart=/usr/bin/teleopd run", f"ExecStart={true} run"))
        p = subprocess.run(["systemd-analyze", "verify", "--man=no", str(copy)],
                           capture_output=True, text=True, timeout=60)
        assert (0, "") == (p.returncode, p.stderr.strip()), p.stderr


class TestService:
    d = directives(UNIT)

    @pytest.mark.parametrize("key,value", [
        ("Type", "notify"), ("NotifyAccess", "main"), ("WatchdogSec", "2s"),
        ("Restart", "on-failure"), ("User", "teleopd"), ("Group", "teleopd"),
        ("DynamicUser", "no"), ("StateDirectory", "teleopd"), ("RuntimeDirectory", "teleopd"),
        ("ConfigurationDirectory", "teleopd"), ("LimitRTPRIO", "80"),
        ("LimitMEMLOCK", "infinity"), ("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"),
        ("ProtectHome", "yes"), ("PrivateTmp", "yes"), ("ProtectKernelTunables", "yes"),
        ("ProtectKernelModules", "yes"), ("ProtectControlGroups", "yes"),
        ("LockPersonality", "yes"), ("MemoryDenyWriteExecute", "no"),
        ("TimeoutStopSec", "5s"), ("KillSignal", "SIGTERM"), ("DevicePolicy", "closed"),
        ("SupplementaryGroups", "dialout"), ("RestrictRealtime", "no"),
        ("ExecStart", "/usr/bin/teleopd run --config /etc/teleopd/teleopd.toml"),
    ])
    def test_directive(self, key: str, value: str) -> None:
        """Each key directive is present once with the documented value."""
        assert value == one(self.d, "Service", key)

    def test_capabilities_are_exactly_rt(self) -> None:
        """Only CAP_SYS_NICE and CAP_IPC_LOCK, both ambient and bounding."""
        caps = {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
        assert caps == set(one(self.d, "Service", "AmbientCapabilities").split())
        assert caps == set(one(self.d, "Service", "CapabilityBoundingSet").split())

    def test_address_families(self) -> None:
        """zenoh (INET), SocketCAN, netlink, unix; nothing else."""
        assert {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN", "AF_NETLINK"} == set(
            one(self.d, "Service", "RestrictAddressFamilies").split())

    def test_serial_devices_allowed(self) -> None:
        """The closed device policy still lets the serial adapters in."""
        allowed = " ".join(self.d[("Service", "DeviceAllow")])
        assert "char-ttyACM" in allowed and "char-ttyUSB" in allowed

    def test_restart_sec_present(self) -> None:
        """Restarts are spaced, not a tight loop."""
        assert one(self.d, "Service", "RestartSec").endswith("s")


class TestNetwork:
    @pytest.mark.parametrize("name,iface,bitrate", [("80-can-arm.network", "can0", "1M"),
                                                    ("80-can-ft.network", "can1", "250K")])
    def test_can_bus(self, name: str, iface: str, bitrate: str) -> None:
        """Arm bus at 1 Mbit/s, sensor bus at 250 kbit/s, bus-off auto-restart."""
        d = directives(ROOT / name)
        assert iface == one(d, "Match", "Name")
        assert bitrate == one(d, "CAN", "BitRate")
        assert one(d, "CAN", "RestartSec").endswith("ms")

    def test_sysusers_creates_user_in_dialout(self) -> None:
        """The sysusers snippet creates teleopd and adds it to dialout."""
        lines = [ln.split() for ln in (ROOT / "teleopd.sysusers").read_text().splitlines()
                 if ln.strip() and not ln.startswith("#")]
        assert ["u", "teleopd"] == lines[0][:2]
        assert ["m", "teleopd", "dialout"] == lines[1]
