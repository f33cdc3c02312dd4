"""
The out-of-tree plugin in plugins/ is found purely through its entry point once installed.

The distribution is installed into a temporary directory (not the project venv) and a fresh
interpreter with that directory on its path must list it, resolve it by name through the
registry, validate its options, and run it through the driver lifecycle.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "plugins" / "teleopd-driver-example"

PROBE = r"""
import asyncio, json
from teleopd.drivers import registry
names = [i.name for i in registry.installed()]
drv = registry.create("thermometer", "example-fixed-thermometer", {"celsius": 31.5}, "thermometer")
async def life():
    await drv.open(); await drv.configure(); await drv.start()
    t = drv.read()
    h = drv.health()
    await drv.stop(); await drv.close()
    return t.celsius, h.level.name
celsius, level = asyncio.run(life())
try:
    registry.create("thermometer", "example-fixed-thermometer", {"celsius": 500}, "thermometer")
    bad = "accepted"
except Exception as exc:
    bad = str(exc)
print(json.dumps({"names": names, "celsius": celsius, "level": level, "bad": bad,
                  "module": type(drv).__module__}))
"""


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    target = tmp_path_factory.mktemp("plugin-site")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--disable-pip-version-check", "--target", str(target), str(PLUGIN)],
        capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        pytest.fail(f"installing the example plugin failed:\n{proc.stdout}\n{proc.stderr}")
    return target


class TestExamplePlugin:
    def test_loaded_through_entry_point(self, plugin_site: Path) -> None:
        """Installed elsewhere, the plugin is listed, created by name and runs its lifecycle."""
        import json

        env = dict(os.environ, PYTHONPATH=str(plugin_site))
        out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                             env=env, timeout=60)
        assert out.returncode == 0, out.stderr
        res = json.loads(out.stdout.strip().splitlines()[-1])
        assert "example-fixed-thermometer" in res["names"]
        assert res["module"] == "teleopd_driver_example.thermometer"
        assert res["celsius"] == 31.5
        assert res["level"] == "OK"
        assert "thermometer.options.celsius" in res["bad"]

    def test_absent_without_install(self) -> None:
        """Without the install the name is unknown, and the error lists the installed drivers."""
        from teleopd.drivers import registry
        from teleopd.core.errors import ConfigError

        with pytest.raises(ConfigError) as exc:
            registry.create("thermometer", "example-fixed-thermometer", {}, "thermometer")
        msg = str(exc.value)
        assert "unknown driver 'example-fixed-thermometer'" in msg
        assert "sim-arm" in msg
