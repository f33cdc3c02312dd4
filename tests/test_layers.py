"""Layer rules and import graph of teleopd, checked from the source by tools/layer_metrics.py.

``python tools/layer_metrics.py`` prints the same findings as a table.  ``TestLayers`` checks the
real package; ``TestChecker`` checks the checker on small synthetic packages.
"""

from __future__ import annotations

import importlib.util
import sys
import textwrap
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHECKER = ROOT / "tools" / "layer_metrics.py"


def _load_checker() -> ModuleType:
    spec = importlib.util.spec_from_file_location("layer_metrics", CHECKER)
    assert spec is not None and spec.loader is not None, CHECKER
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod       # dataclasses look their module up while being built
    spec.loader.exec_module(mod)
    return mod


lm = _load_checker()

STRING_GETATTR_MAX: int = lm.STRING_GETATTR_MAX
LOCAL_IMPORTS_MAX: int = lm.LOCAL_IMPORTS_MAX
TYPE_IGNORE_MAX: int = lm.TYPE_IGNORE_MAX


def _require(ok: bool, title: str, lines: list[str]) -> None:
    """Fail with the findings, one `file:line: ...` per line (not pytest's repr of the report)."""
    if not ok:
        pytest.fail(f"{title} ({len(lines)}):\n" + "\n".join(f"  {x}" for x in lines),
                    pytrace=False)


@pytest.fixture(scope="module")
def report() -> Any:     # an lm.Report (the checker is loaded from its path)
    return lm.scan(ROOT)


class TestLayers:
    def test_parses(self, report: Any) -> None:
        """Every teleopd module parses (else the graph below is incomplete)."""
        found = report.parse_errors
        _require(not found, "unparsable", [f.describe() for f in found])

    def test_no_import_cycles(self, report: Any) -> None:
        """No cycle among teleopd modules, counting every kind of import: module-level,
        TYPE_CHECKING, function-local, relative, import_module("...") and "module:Class"."""
        found = report.cycles
        _require(not found, "import cycles", [c.describe() for c in found])

    def test_layer_directions(self, report: Any) -> None:
        """No import against the layer table (lm.LAYER_RULES, as in docs/architecture.md)."""
        found = report.layer_violations
        _require(not found, "layer violations", [v.describe() for v in found])

    def test_no_attribute_patching(self, report: Any) -> None:
        """Nothing bolts attributes onto shared objects: no setattr / object.__setattr__ /
        __dict__ writes, and no `# type: ignore[attr-defined]` (or bare ignore) on a line that
        assigns to an attribute (mypy then proves every attribute assigned is declared)."""
        found = report.patching
        _require(not found, "attribute patching", [f.describe() for f in found])

    def test_string_getattr_budget(self, report: Any) -> None:
        """At most STRING_GETATTR_MAX getattr/hasattr(obj, "literal") on anything but
        self/cls/a module: optional state is a declared attribute, not a probe."""
        found = report.string_getattrs
        _require(len(found) <= STRING_GETATTR_MAX,
                 f"string getattr/hasattr, max {STRING_GETATTR_MAX}",
                 [f.describe() for f in found])

    def test_local_import_budget(self, report: Any) -> None:
        """At most LOCAL_IMPORTS_MAX function-local import statements of teleopd modules
        (each one hides a dependency, usually a cycle, from the module header)."""
        found = report.local_import_statements
        _require(len(found) <= LOCAL_IMPORTS_MAX,
                 f"function-local teleopd imports, max {LOCAL_IMPORTS_MAX}",
                 [lm.describe_statement(g) for g in found])

    def test_type_ignore_budget(self, report: Any) -> None:
        """At most TYPE_IGNORE_MAX `# type: ignore` comments in teleopd/."""
        found = report.type_ignores
        _require(len(found) <= TYPE_IGNORE_MAX, f"type: ignore comments, max {TYPE_IGNORE_MAX}",
                 [t.describe() for t in found])

    def test_type_ignores_have_code_and_reason(self, report: Any) -> None:
        """Every `# type: ignore` names its error code and says why, in a trailing comment:
        `# type: ignore[override]  # typed per key`."""
        found = report.unexplained_ignores
        _require(not found, "type: ignore without code + reason",
                 [t.describe() for t in found])


# ------------------------------------------------------------------ the checker, on toy packages


def _pkg(tmp_path: Path, files: dict[str, str]) -> Any:
    """Write a synthetic ``teleopd`` package under tmp_path and scan it."""
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text).lstrip("\n"), encoding="utf-8")
    return lm.scan(tmp_path)


def _edges(report: Any) -> set[tuple[str, str, str]]:
    return {(s.source, s.target, s.kind) for s in report.internal_imports}


class TestChecker:
    def test_cycle_via_function_local_import(self, tmp_path: Path) -> None:
        """A cycle closed by an import inside a function is a cycle, and a local import."""
        r = _pkg(tmp_path, {
            "teleopd/__init__.py": "",
            "teleopd/a.py": "import teleopd.b\n",
            "teleopd/b.py": """
                def f():
                    from teleopd import a
                    return a
            """,
        })
        assert [c.chain for c in r.cycles] == ["teleopd.a -> teleopd.b -> teleopd.a"]
        # `from teleopd import a` names the submodule teleopd.a, not the package.
        assert ("teleopd.b", "teleopd.a", lm.FUNCTION_LOCAL) in _edges(r)
        assert [(s.path, s.line) for s in r.local_imports] == [("teleopd/b.py", 2)]
        text = "\n".join(c.describe() for c in r.cycles)
        assert "teleopd/b.py:2" in text and "teleopd/a.py:1" in text

    def test_cycle_via_type_checking_import(self, tmp_path: Path) -> None:
        """Imports under `if TYPE_CHECKING:` / `if typing.TYPE_CHECKING:` are edges too."""
        r = _pkg(tmp_path, {
            "teleopd/__init__.py": "",
            "teleopd/a.py": "from teleopd.b import B\n",
            "teleopd/b.py": """
                from typing import TYPE_CHECKING
                B = 1
                if TYPE_CHECKING:
                    from teleopd.a import A
            """,
            "teleopd/c.py": """
                import typing
                if typing.TYPE_CHECKING:
                    import teleopd.a
                else:
                    import teleopd.b
            """,
        })
        assert [c.chain for c in r.cycles] == ["teleopd.a -> teleopd.b -> teleopd.a"]
        assert ("teleopd.b", "teleopd.a", lm.TYPE_CHECKING_KIND) in _edges(r)
        assert ("teleopd.c", "teleopd.a", lm.TYPE_CHECKING_KIND) in _edges(r)
        assert ("teleopd.c", "teleopd.b", lm.MODULE_LEVEL) in _edges(r)   # the else: runs
        assert [(f.path, f.line) for f in r.type_checking_blocks] == [
            ("teleopd/b.py", 3), ("teleopd/c.py", 2)]

    def test_module_class_string_and_import_module(self, tmp_path: Path) -> None:
        """"teleopd.x:Name" strings and import_module("teleopd.x") literals are imports;
        non-literal import_module() calls are listed as not followed."""
        r = _pkg(tmp_path, {
            "teleopd/__init__.py": "",
            "teleopd/app/__init__.py": "",
            "teleopd/app/config.py": """
                import importlib
                TABLE = {"arm": "teleopd.drivers.arm:Arm"}
                def load(mod):
                    importlib.import_module("teleopd.drivers.arm")
                    return importlib.import_module(mod)
            """,
            "teleopd/drivers/arm.py": "from teleopd.app import config\n",
        })
        assert ("teleopd.app.config", "teleopd.drivers.arm", lm.STRING) in _edges(r)
        assert ("teleopd.app.config", "teleopd.drivers.arm", lm.IMPORTLIB) in _edges(r)
        assert [c.chain for c in r.cycles] == [
            "teleopd.app.config -> teleopd.drivers.arm -> teleopd.app.config"]
        assert [(f.path, f.line) for f in r.dynamic_imports] == [("teleopd/app/config.py", 5)]
        # drivers -> app is forbidden, whatever kind of import it is
        [v] = r.layer_violations
        assert v.site.where == "teleopd/drivers/arm.py:1"
        assert "teleopd.drivers must not import teleopd.app" in v.describe()
        # the string does not count as a function-local import; the literal call does
        assert [s.kind for s in r.local_imports] == [lm.IMPORTLIB]

    def test_relative_imports(self, tmp_path: Path) -> None:
        """Relative imports resolve against the package, submodule vs name in __init__."""
        r = _pkg(tmp_path, {
            "teleopd/__init__.py": "X = 1\n",
            "teleopd/top.py": "",
            "teleopd/pkg/__init__.py": "from . import x\nfrom .x import f\n",
            "teleopd/pkg/x.py": """
                from . import y, VALUE
                from .y import g
                from .. import top, X
                from ..other import z
                from .sub.deep import h
            """,
            "teleopd/pkg/y.py": "",
            "teleopd/pkg/sub/deep.py": "",        # namespace package pkg.sub
            "teleopd/other/__init__.py": "z = 0\n",
        })
        got = {(s.source, s.target) for s in r.internal_imports}
        assert got == {
            ("teleopd.pkg", "teleopd.pkg.x"),
            ("teleopd.pkg.x", "teleopd.pkg.y"), ("teleopd.pkg.x", "teleopd.pkg"),
            ("teleopd.pkg.x", "teleopd.top"), ("teleopd.pkg.x", "teleopd"),
            ("teleopd.pkg.x", "teleopd.other"), ("teleopd.pkg.x", "teleopd.pkg.sub.deep"),
        }
        assert not r.unresolved
        # pkg/__init__ imports x and x takes VALUE from pkg: a real cycle through __init__
        assert [c.chain for c in r.cycles] == ["teleopd.pkg -> teleopd.pkg.x -> teleopd.pkg"]

    def test_implied_parent_package_is_not_an_edge(self, tmp_path: Path) -> None:
        """Importing teleopd.a.b names teleopd.a.b only: siblings do not cycle via __init__."""
        r = _pkg(tmp_path, {
            "teleopd/__init__.py": "",
            "teleopd/a/__init__.py": "from teleopd.a.b import B\n",
            "teleopd/a/b.py": "from teleopd.a.c import C\nB = C\n",
            "teleopd/a/c.py": "C = 1\n",
            "teleopd/ghost.py": "import teleopd.nowhere\n",
        })
        assert not r.cycles
        assert [s.target for s in r.unresolved] == ["teleopd.nowhere"]

    def test_forbidden_directions(self, tmp_path: Path) -> None:
        """The layer table: forbidden packages, `only` lists, libraries, sim only from app."""
        r = _pkg(tmp_path, {
            "teleopd/__init__.py": "",
            "teleopd/sim/__init__.py": "",
            "teleopd/sim/rig.py": "from teleopd.sim import model\n",   # sim may import sim
            "teleopd/sim/model.py": "",
            "teleopd/app/cli.py": "import teleopd.sim.rig\n",           # app may import sim
            "teleopd/drivers/d.py": "from teleopd.sim.rig import resolve\n",
            "teleopd/services/s.py": "def f():\n    import teleopd.sim\n",
            "teleopd/core/m.py": "import asyncio\nfrom teleopd.core import n\n"
                                 "from teleopd.runtime import log\n",
            "teleopd/core/n.py": "",
            "teleopd/runtime/log.py": "",
            "teleopd/transport/t.py": "from teleopd.transport import u\nimport teleopd.core.n\n"
                                      "from teleopd.runtime.log import x\n",
            "teleopd/transport/u.py": "",
            "teleopd/pipeline/p.py": """
                from __future__ import annotations
                import math
                import time
                from typing import TYPE_CHECKING
                if TYPE_CHECKING:
                    from pathlib import Path
                    import os.path
                    import json
                def f():
                    import os
                    import logging.handlers
            """,
        })
        got = {(v.site.where, v.site.target): v.rules for v in r.layer_violations}
        assert got == {
            ("teleopd/core/m.py:1", "asyncio"): ("teleopd.core must not import asyncio",),
            ("teleopd/core/m.py:3", "teleopd.runtime.log"): (
                "teleopd.core may import only teleopd.core",),
            ("teleopd/drivers/d.py:1", "teleopd.sim.rig"): (
                "teleopd.drivers must not import teleopd.sim",
                "teleopd must not import teleopd.sim"),
            ("teleopd/pipeline/p.py:3", "time"): ("teleopd.pipeline must not import time",),
            ("teleopd/pipeline/p.py:8", "json"): ("teleopd.pipeline must not import json",),
            ("teleopd/pipeline/p.py:10", "os"): (
                "teleopd.pipeline must not import os (allowed only under TYPE_CHECKING)",),
            ("teleopd/pipeline/p.py:11", "logging.handlers"): (
                "teleopd.pipeline must not import logging",),
            ("teleopd/services/s.py:2", "teleopd.sim"): (
                "teleopd.services must not import teleopd.sim",
                "teleopd must not import teleopd.sim"),
            ("teleopd/transport/t.py:3", "teleopd.runtime.log"): (
                "teleopd.transport may import only teleopd.core",),
        }
        out = lm.render(r)
        assert "teleopd/services/s.py:2: teleopd.services.s -> teleopd.sim" in out

    def test_type_ignore_needs_code_and_reason(self, tmp_path: Path) -> None:
        """A type: ignore without [code] or without a trailing reason comment is flagged;
        a tool directive alone is no reason; text inside strings is not a comment."""
        r = _pkg(tmp_path, {
            "teleopd/__init__.py": "",
            "teleopd/m.py": """
                a: int = "x"  # type: ignore[assignment]
                b: int = "x"  # type: ignore  # bare, with a reason
                c: int = "x"  # type: ignore[assignment]  # a str on purpose
                d = {k: v for k, v in []}  # type: ignore[misc]  # noqa: C416
                e = {k: v for k, v in []}  # type: ignore[misc]  # noqa: C416 - pairs
                s = "# type: ignore"
                t = '''
                x = 1  # type: ignore
                '''
            """,
        })
        assert [(t.line, t.codes, t.ok) for t in r.type_ignores] == [
            (1, ("assignment",), False), (2, (), False), (3, ("assignment",), True),
            (4, ("misc",), False), (5, ("misc",), True)]
        assert [t.line for t in r.unexplained_ignores] == [1, 2, 4]
        assert "without bracketed code" in r.type_ignores[1].describe()

    def test_attribute_patching(self, tmp_path: Path) -> None:
        """setattr, object.__setattr__, __dict__ writes and attr-defined/bare ignores on
        attribute assignments are patching; `self.x` declarations and reads are not."""
        r = _pkg(tmp_path, {
            "teleopd/__init__.py": "",
            "teleopd/m.py": """
                import os
                def f(d, v):
                    setattr(d, "x", 1)
                    d.law = v  # type: ignore[attr-defined]  # even with a reason
                    d.a, d.b = v  # type: ignore
                    d.c = v  # type: ignore[assignment]  # a different error
                    y = d.missing  # type: ignore[attr-defined]  # a read
                    object.__setattr__(d, "z", 1)
                    d.__dict__["w"] = 1
                    vars(d).update(w=2)
                    return y
                class C:
                    def __init__(self) -> None:
                        self.fd: int = os.nope()  # type: ignore[attr-defined]  # platform
                        object.__setattr__(self, "k", 1)
            """,
        })
        assert [f.line for f in r.patching] == [3, 4, 5, 8, 9, 10]
        assert "d.a, d.b" in r.patching[2].message

    def test_string_getattr(self, tmp_path: Path) -> None:
        """getattr/hasattr with a literal name count, except on self, cls and modules."""
        r = _pkg(tmp_path, {
            "teleopd/__init__.py": "",
            "teleopd/sub.py": "",
            "teleopd/m.py": """
                import os
                import os.path as osp
                from teleopd import sub
                def f(d, name):
                    getattr(d, "law", None)
                    hasattr(d.ft, "calibration")
                    getattr(d, name)
                    getattr(os, "O_CLOEXEC", 0)
                    hasattr(osp, "join")
                    getattr(sub, "x", None)
                class C:
                    def g(self):
                        return getattr(self, "x", None)
            """,
        })
        assert [f.line for f in r.string_getattrs] == [5, 6]

    def test_local_imports_count_statements(self, tmp_path: Path) -> None:
        """Function-local teleopd imports count per statement; stdlib ones do not count."""
        r = _pkg(tmp_path, {
            "teleopd/__init__.py": "",
            "teleopd/t/__init__.py": """
                def build():
                    import json
                    from teleopd.t import a, b
                    from . import c
                    return a, b, c, json
            """,
            "teleopd/t/a.py": "",
            "teleopd/t/b.py": "",
            "teleopd/t/c.py": "",
        })
        assert [[s.target for s in g] for g in r.local_import_statements] == [
            ["teleopd.t.a", "teleopd.t.b"], ["teleopd.t.c"]]
        assert r.metrics()[5] == ("function-local teleopd imports", 2, LOCAL_IMPORTS_MAX)

    def test_several_cycles_reported_separately(self, tmp_path: Path) -> None:
        """Every edge on a cycle appears in a reported chain (one shortest cycle per edge)."""
        r = _pkg(tmp_path, {
            "teleopd/__init__.py": "",
            "teleopd/a.py": "import teleopd.b\nimport teleopd.c\n",
            "teleopd/b.py": "import teleopd.a\n",
            "teleopd/c.py": "import teleopd.d\n",
            "teleopd/d.py": "import teleopd.a\n",
            "teleopd/x.py": "import teleopd.y\n",
            "teleopd/y.py": "import teleopd.x\n",
        })
        assert [c.chain for c in r.cycles] == [
            "teleopd.a -> teleopd.b -> teleopd.a",
            "teleopd.x -> teleopd.y -> teleopd.x",
            "teleopd.a -> teleopd.c -> teleopd.d -> teleopd.a",
        ]

    def test_script_exit_code(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """The script prints the table and exits 1 on a violation, 0 on a clean package."""
        _pkg(tmp_path, {"teleopd/__init__.py": "", "teleopd/core/m.py": "import math\n"})
        assert lm.main([str(tmp_path)]) == 0
        assert "import cycles" in capsys.readouterr().out
        (tmp_path / "teleopd/core/m.py").write_text("import teleopd.core.n\n")
        (tmp_path / "teleopd/core/n.py").write_text("def f():\n    import teleopd.core.m\n")
        assert lm.main([str(tmp_path)]) == 1
        out = capsys.readouterr().out
        assert "teleopd.core.m -> teleopd.core.n -> teleopd.core.m" in out
        assert out.rstrip().endswith("FAIL")
