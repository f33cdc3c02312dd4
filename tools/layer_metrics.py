"""Import graph and layer rules of the teleopd package, checked from the source (ast + tokenize).

    python tools/layer_metrics.py [ROOT]     table of metrics, every finding with file:line;
                                             exit code 1 on any violation

Nothing is imported: every ``teleopd/**/*.py`` is parsed, so a module that fails to import (or
that only imports something under ``if TYPE_CHECKING:``, inside a function, or by name in a lazy
"module:Class" table) is still seen.  ``tests/test_layers.py`` runs the same checks under pytest.

What counts as an import of a teleopd module (every kind is an edge of the graph):
  * ``import teleopd.a.b`` / ``from teleopd.a import b`` at module level, in class bodies,
    under ``if TYPE_CHECKING:``, and inside functions (function-local);
  * ``from teleopd.a import y``: the edge goes to ``teleopd.a.y`` when that is a module
    (``teleopd/a/y.py`` or package ``teleopd/a/y/``), else to ``teleopd.a`` (``y`` is a name);
  * relative imports, resolved against the importing module's package;
  * ``importlib.import_module("teleopd.a")`` / ``__import__("teleopd.a")`` with a literal;
  * string constants ``"teleopd.a.b:Name"`` (lazy "module:Class" tables).
An import of ``teleopd.a.b`` also runs ``teleopd/a/__init__.py``; that implied edge to the
package is not counted, only the edge to the module named (see ``scan``).
"""

from __future__ import annotations

import ast
import io
import re
import sys
import tokenize
from collections import defaultdict, deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

PACKAGE = "teleopd"

# Budgets of the metrics (the test fails above them; lower them as the refactor lands).
STRING_GETATTR_MAX = 3    # getattr/hasattr(obj, "literal") on anything but self/cls/a module
LOCAL_IMPORTS_MAX = 8     # imports of teleopd modules inside a def / async def body
TYPE_IGNORE_MAX = 15      # `# type: ignore` comments in teleopd/


class LayerRule(NamedTuple):
    """What the modules under ``layer`` may import (``teleopd.X``: the module or anything under it).

    forbid: teleopd modules it must not import.
    only:   if set, the only teleopd modules it may import (the layer itself is always allowed).
    libs:   top-level third-party / stdlib modules it must not import (any kind of import).
    libs_ok_if_type_checking: of ``libs``, those allowed inside ``if TYPE_CHECKING:``.
    exempt: modules under ``layer`` the rule does not apply to.
    allow:  targets allowed although under a ``forbid`` prefix (a narrower permission).
    """

    layer: str
    forbid: tuple[str, ...] = ()
    only: tuple[str, ...] | None = None
    libs: tuple[str, ...] = ()
    libs_ok_if_type_checking: tuple[str, ...] = ()
    exempt: tuple[str, ...] = ()
    allow: tuple[str, ...] = ()


# The architecture, as a table (docs/architecture.md, "Layers").
LAYER_RULES: tuple[LayerRule, ...] = (
    # drivers: wire formats and units only; nothing above them.
    LayerRule("teleopd.drivers",
              forbid=("teleopd.sim", "teleopd.app", "teleopd.tasks", "teleopd.services",
                      "teleopd.pipeline", "teleopd.ctl", "teleopd.station")),
    # pipeline: pure stages, no I/O, no clock reads (time is passed in), counters not logs.
    LayerRule("teleopd.pipeline",
              forbid=("teleopd.app", "teleopd.tasks", "teleopd.services", "teleopd.drivers",
                      "teleopd.sim", "teleopd.runtime", "teleopd.ctl", "teleopd.transport",
                      "teleopd.station"),
              libs=("structlog", "logging", "zenoh", "can", "serial", "socket", "asyncio",
                    "subprocess", "matplotlib", "time", "os", "shutil", "pathlib", "tomllib",
                    "json"),
              libs_ok_if_type_checking=("pathlib", "os")),
    # core: messages, keys, errors, wire structs; depends on nothing else in teleopd, no I/O.
    LayerRule("teleopd.core",
              only=("teleopd.core",),
              libs=("zenoh", "can", "serial", "structlog", "asyncio")),
    # runtime: ticker, channels, supervisor, sd_notify.
    LayerRule("teleopd.runtime",
              forbid=("teleopd.app", "teleopd.tasks", "teleopd.services", "teleopd.drivers",
                      "teleopd.pipeline", "teleopd.sim", "teleopd.ctl")),
    # tasks: one module per rate, wiring only.
    LayerRule("teleopd.tasks",
              forbid=("teleopd.app", "teleopd.services", "teleopd.sim", "teleopd.ctl")),
    # services: non-real-time (admin API, calibration procedure).
    LayerRule("teleopd.services",
              forbid=("teleopd.app", "teleopd.tasks", "teleopd.sim", "teleopd.ctl")),
    # transport: links (zenoh, CAN sockets); only the core types.
    LayerRule("teleopd.transport", only=("teleopd.core",)),
    # sim: only the app wires the simulated rig in (tests are not scanned).
    LayerRule("teleopd", forbid=("teleopd.sim",), exempt=("teleopd.app", "teleopd.sim")),
    # ctl: the teleopctl client; it may read the driver registry (installed entry points).
    LayerRule("teleopd.ctl",
              forbid=("teleopd.app", "teleopd.tasks", "teleopd.sim", "teleopd.drivers",
                      "teleopd.pipeline"),
              allow=("teleopd.drivers.registry",)),
)

# Kinds of import sites.
MODULE_LEVEL = "module-level"
TYPE_CHECKING_KIND = "type-checking"
FUNCTION_LOCAL = "function-local"
IMPORTLIB = "importlib"
STRING = "module:Class string"

_LAZY_REF = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*")
_TYPE_IGNORE = re.compile(r"#\s*type:\s*ignore\b(?:\[(?P<codes>[^\]]*)\])?")
# A trailing comment that is only a tool directive is no explanation.
_DIRECTIVE = re.compile(r"^(?:noqa\b(?::\s*[A-Z]+[0-9]*(?:\s*,\s*[A-Z]+[0-9]*)*)?"
                        r"|(?:pragma|fmt|pyright|mypy|isort|ruff)\s*:\s*\S*)")


def under(name: str, prefix: str) -> bool:
    """``name`` is the module ``prefix`` or anything under it."""
    return name == prefix or name.startswith(prefix + ".")


# ---------------------------------------------------------------------------------- findings


@dataclass(frozen=True)
class ImportSite:
    """One import of one module at one place in the source."""

    path: str              # importing file, relative to the root (posix)
    line: int
    source: str            # importing module
    target: str            # imported module, absolute (resolved as described above)
    kind: str              # MODULE_LEVEL | TYPE_CHECKING_KIND | FUNCTION_LOCAL | IMPORTLIB | STRING
    text: str              # how it reads in the source
    in_function: bool
    in_type_checking: bool
    internal: bool         # target is in the package
    resolved: bool         # (internal) target exists as a module or package

    @property
    def where(self) -> str:
        return f"{self.path}:{self.line}"

    def describe(self) -> str:
        return f"{self.where}: {self.source} -> {self.target} ({self.kind}: {self.text})"


@dataclass(frozen=True)
class Finding:
    path: str
    line: int
    message: str

    @property
    def where(self) -> str:
        return f"{self.path}:{self.line}"

    def describe(self) -> str:
        return f"{self.where}: {self.message}"


@dataclass(frozen=True)
class Violation:
    site: ImportSite
    rules: tuple[str, ...]

    def describe(self) -> str:
        return f"{self.site.describe()}  -- {'; '.join(self.rules)}"


@dataclass(frozen=True)
class TypeIgnore:
    path: str
    line: int
    comment: str
    codes: tuple[str, ...]     # () for a bare `# type: ignore`
    reason: str                # the explanatory trailing comment, "" if none

    @property
    def ok(self) -> bool:
        return bool(self.codes) and bool(self.reason)

    @property
    def problem(self) -> str:
        missing = [w for w, ok in (("bracketed code", self.codes), ("reason", self.reason))
                   if not ok]
        return "without " + " and ".join(missing) if missing else ""

    def describe(self) -> str:
        tail = f"  -- {self.problem}" if self.problem else ""
        return f"{self.path}:{self.line}: {self.comment}{tail}"


@dataclass(frozen=True)
class Cycle:
    modules: tuple[str, ...]                       # a, b, c for a -> b -> c -> a
    edges: tuple[tuple[ImportSite, ...], ...]      # import sites of a->b, b->c, c->a

    @property
    def chain(self) -> str:
        return " -> ".join((*self.modules, self.modules[0]))

    def describe(self) -> str:
        lines = [self.chain]
        for sites in self.edges:
            more = f" (+{len(sites) - 1} more)" if len(sites) > 1 else ""
            lines.append(f"    {sites[0].describe()}{more}")
        return "\n".join(lines)


@dataclass
class Report:
    root: Path
    modules: dict[str, str] = field(default_factory=dict)   # module -> file (relative)
    imports: list[ImportSite] = field(default_factory=list)
    cycles: list[Cycle] = field(default_factory=list)
    layer_violations: list[Violation] = field(default_factory=list)
    patching: list[Finding] = field(default_factory=list)
    string_getattrs: list[Finding] = field(default_factory=list)
    type_ignores: list[TypeIgnore] = field(default_factory=list)
    type_checking_blocks: list[Finding] = field(default_factory=list)
    dynamic_imports: list[Finding] = field(default_factory=list)
    parse_errors: list[Finding] = field(default_factory=list)

    @property
    def internal_imports(self) -> list[ImportSite]:
        return [s for s in self.imports if s.internal]

    @property
    def local_imports(self) -> list[ImportSite]:
        """Function-local imports of teleopd modules: import statements and literal
        import_module() calls in a def / async def body (lazy strings are not imports here)."""
        return [s for s in self.imports if s.internal and s.in_function and s.kind != STRING]

    @property
    def local_import_statements(self) -> list[list[ImportSite]]:
        """``local_imports`` per statement: `from teleopd.t import a, b` counts once."""
        by_stmt: dict[tuple[str, int], list[ImportSite]] = defaultdict(list)
        for s in self.local_imports:
            by_stmt[(s.path, s.line)].append(s)
        return [by_stmt[k] for k in sorted(by_stmt)]

    @property
    def unresolved(self) -> list[ImportSite]:
        return [s for s in self.imports if s.internal and not s.resolved]

    @property
    def unexplained_ignores(self) -> list[TypeIgnore]:
        return [t for t in self.type_ignores if not t.ok]

    def metrics(self) -> list[tuple[str, int, int | None]]:
        """(name, count, max) rows; max None = reported, not enforced."""
        return [
            ("parse errors", len(self.parse_errors), 0),
            ("import cycles", len(self.cycles), 0),
            ("layer violations", len(self.layer_violations), 0),
            ("attribute patching", len(self.patching), 0),
            ("string getattr/hasattr", len(self.string_getattrs), STRING_GETATTR_MAX),
            ("function-local teleopd imports", len(self.local_import_statements),
             LOCAL_IMPORTS_MAX),
            ("type: ignore comments", len(self.type_ignores), TYPE_IGNORE_MAX),
            ("  without code + reason", len(self.unexplained_ignores), 0),
            ("if TYPE_CHECKING: blocks", len(self.type_checking_blocks), None),
            ("unresolved teleopd imports", len(self.unresolved), None),
            ("dynamic imports (not followed)", len(self.dynamic_imports), None),
        ]

    @property
    def failed(self) -> bool:
        return any(mx is not None and n > mx for _, n, mx in self.metrics())


# ----------------------------------------------------------------------------------- modules


class _Index:
    """Module names <-> files of the package under ``root``."""

    def __init__(self, root: Path, package: str) -> None:
        self.root = root
        self.package = package
        self.files: dict[str, Path] = {}     # module -> file
        self.packages: set[str] = set()      # every package, namespace packages included
        base = root / package
        for path in sorted(base.rglob("*.py")):
            rel = path.relative_to(root).with_suffix("")
            parts = rel.parts
            if not all(p.isidentifier() for p in parts):
                continue
            if parts[-1] == "__init__":
                parts = parts[:-1]
            self.files[".".join(parts)] = path
            for i in range(1, len(rel.parts)):
                self.packages.add(".".join(rel.parts[:i]))

    def module_file(self, name: str) -> Path | None:
        """``a.b`` -> ``a/b.py`` or ``a/b/__init__.py`` (None for a namespace package)."""
        return self.files.get(name)

    def exists(self, name: str) -> bool:
        return name in self.files or name in self.packages

    @staticmethod
    def is_package(path: Path) -> bool:
        return path.name == "__init__.py"

    def internal(self, name: str) -> bool:
        return under(name, self.package)

    def rel(self, path: Path) -> str:
        return path.relative_to(self.root).as_posix()


def _type_checking_branch(test: ast.expr) -> str | None:
    """'body' for ``if TYPE_CHECKING:``, 'orelse' for ``if not TYPE_CHECKING:``."""
    def is_tc(e: ast.expr) -> bool:
        return (isinstance(e, ast.Name) and e.id == "TYPE_CHECKING"
                or isinstance(e, ast.Attribute) and e.attr == "TYPE_CHECKING")
    if is_tc(test):
        return "body"
    if isinstance(test, ast.UnaryOp) and isinstance(test.op, ast.Not) and is_tc(test.operand):
        return "orelse"
    return None


def _dotted(e: ast.expr) -> str | None:
    if isinstance(e, ast.Name):
        return e.id
    if isinstance(e, ast.Attribute):
        head = _dotted(e.value)
        return None if head is None else f"{head}.{e.attr}"
    return None


def _is_self(e: ast.expr) -> bool:
    return isinstance(e, ast.Name) and e.id == "self"


def _is_dict_of(e: ast.expr) -> ast.expr | None:
    """The object whose ``__dict__`` ``e`` is (``x.__dict__`` or ``vars(x)``), not ``self``."""
    obj: ast.expr | None = None
    if isinstance(e, ast.Attribute) and e.attr == "__dict__":
        obj = e.value
    elif (isinstance(e, ast.Call) and isinstance(e.func, ast.Name) and e.func.id == "vars"
          and len(e.args) == 1):
        obj = e.args[0]
    return None if obj is None or _is_self(obj) else obj


def _short(text: str, n: int = 90) -> str:
    text = " ".join(text.split())
    return text if len(text) <= n else text[: n - 3] + "..."


class _Visitor(ast.NodeVisitor):
    def __init__(self, index: _Index, module: str, path: Path, report: Report) -> None:
        self.ix = index
        self.module = module
        self.relpath = index.rel(path)
        self.package = module if index.is_package(path) else module.rpartition(".")[0]
        self.report = report
        self.functions = 0
        self.type_checking = 0
        self.module_names: set[str] = set()           # names bound to modules in this file
        self.attr_assign_lines: dict[int, list[str]] = defaultdict(list)

    # -- context ---------------------------------------------------------------------------

    @property
    def kind(self) -> str:
        if self.type_checking:
            return TYPE_CHECKING_KIND
        return FUNCTION_LOCAL if self.functions else MODULE_LEVEL

    def _site(self, node: ast.stmt | ast.expr, target: str, kind: str, text: str) -> None:
        internal = self.ix.internal(target)
        self.report.imports.append(ImportSite(
            path=self.relpath, line=node.lineno, source=self.module, target=target, kind=kind,
            text=_short(text), in_function=self.functions > 0,
            in_type_checking=self.type_checking > 0, internal=internal,
            resolved=not internal or self.ix.exists(target)))

    def _visit_function(self, node: ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda) -> None:
        # Decorators, defaults and annotations run where the def is; the body runs later.
        if not isinstance(node, ast.Lambda):
            for d in node.decorator_list:
                self.visit(d)
            if node.returns is not None:
                self.visit(node.returns)
        self.visit(node.args)
        self.functions += 1
        for stmt in node.body if isinstance(node.body, list) else [node.body]:
            self.visit(stmt)
        self.functions -= 1

    visit_FunctionDef = _visit_function
    visit_AsyncFunctionDef = _visit_function
    visit_Lambda = _visit_function

    def visit_If(self, node: ast.If) -> None:
        branch = _type_checking_branch(node.test)
        if branch is not None:
            self.report.type_checking_blocks.append(
                Finding(self.relpath, node.lineno, f"if {ast.unparse(node.test)}:"))
        self.visit(node.test)
        for name, body in (("body", node.body), ("orelse", node.orelse)):
            tc = branch == name
            self.type_checking += tc
            for stmt in body:
                self.visit(stmt)
            self.type_checking -= tc

    # -- imports ---------------------------------------------------------------------------

    def _absolute(self, module: str | None, level: int) -> str | None:
        if level == 0:
            return module
        parts = self.package.split(".") if self.package else []
        if level - 1 >= len(parts):
            return None     # beyond the top-level package
        base = parts[: len(parts) - (level - 1)]
        return ".".join([*base, *([module] if module else [])]) or None

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            text = f"import {alias.name}" + (f" as {alias.asname}" if alias.asname else "")
            self._site(node, alias.name, self.kind, text)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        dots = "." * node.level
        base = self._absolute(node.module, node.level)
        if base is None:
            self.report.parse_errors.append(Finding(
                self.relpath, node.lineno,
                f"relative import beyond the top-level package: from {dots}{node.module or ''}"))
            return
        if not self.ix.internal(base):
            self._site(node, base, self.kind, ast.unparse(node))
            return
        by_target: dict[str, list[str]] = defaultdict(list)
        for alias in node.names:
            sub = f"{base}.{alias.name}"
            # `from teleopd.a import b`: b is the submodule teleopd.a.b if there is one, else a
            # name in teleopd.a.
            by_target[sub if alias.name != "*" and self.ix.exists(sub) else base].append(
                alias.name + (f" as {alias.asname}" if alias.asname else ""))
        for target, names in by_target.items():
            self._site(node, target, self.kind,
                       f"from {dots}{node.module or ''} import {', '.join(names)}")

    def visit_Call(self, node: ast.Call) -> None:
        func = _dotted(node.func) or ""
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
        if name in ("import_module", "__import__") and node.args:
            self._dynamic_import(node, func)
        elif name == "__setattr__" and isinstance(node.func, ast.Attribute):
            # object.__setattr__(obj, "x", v) / obj.__setattr__("x", v); `self` is the
            # frozen-dataclass __post_init__ idiom, not patching a shared object.
            unbound = len(node.args) >= 3
            obj = node.args[0] if unbound else node.func.value
            if not _is_self(obj):
                self._patch(node, _short(ast.unparse(node)))
        elif (name == "update" and isinstance(node.func, ast.Attribute)
              and _is_dict_of(node.func.value) is not None):
            self._patch(node, _short(ast.unparse(node)))
        elif name in ("getattr", "hasattr") and func == name and len(node.args) >= 2:
            obj, attr = node.args[0], node.args[1]
            if isinstance(attr, ast.Constant) and isinstance(attr.value, str):
                obj_name = _dotted(obj)
                if obj_name not in ("self", "cls") and obj_name not in self.module_names:
                    self.report.string_getattrs.append(
                        Finding(self.relpath, node.lineno, _short(ast.unparse(node))))
        self.generic_visit(node)

    def _dynamic_import(self, node: ast.Call, func: str) -> None:
        arg = node.args[0]
        text = ast.unparse(node)
        if not (isinstance(arg, ast.Constant) and isinstance(arg.value, str)):
            self.report.dynamic_imports.append(Finding(self.relpath, node.lineno, _short(text)))
            return
        target: str | None = arg.value
        if arg.value.startswith(".") and func.endswith("import_module"):
            pkg: str | None = None
            if len(node.args) > 1:
                p = node.args[1]
                if isinstance(p, ast.Constant) and isinstance(p.value, str):
                    pkg = p.value
                elif isinstance(p, ast.Name) and p.id in ("__package__", "__name__"):
                    pkg = self.package if p.id == "__package__" else self.module
            level = len(arg.value) - len(arg.value.lstrip("."))
            parts = pkg.split(".") if pkg else []
            target = None
            if pkg and level - 1 < len(parts):
                rest = arg.value[level:]
                target = ".".join([*parts[: len(parts) - (level - 1)], *([rest] if rest else [])])
        if target is None:
            self.report.dynamic_imports.append(Finding(self.relpath, node.lineno, _short(text)))
            return
        self._site(node, target, IMPORTLIB, text)

    def visit_Constant(self, node: ast.Constant) -> None:
        v = node.value
        if isinstance(v, str) and _LAZY_REF.fullmatch(v.strip()):
            mod = v.strip().partition(":")[0]
            if self.ix.internal(mod):
                self._site(node, mod, STRING, repr(v))

    # -- attribute assignment ---------------------------------------------------------------

    def _targets(self, targets: Iterable[ast.expr]) -> None:
        for t in targets:
            if isinstance(t, ast.Attribute):
                # `self.x = ...` in a method declares x for mypy: no attr-defined error can come
                # from that target, so an ignore on the line hides something else.
                if not (self.functions and _is_self(t.value)):
                    for line in range(t.lineno, (t.end_lineno or t.lineno) + 1):
                        self.attr_assign_lines[line].append(ast.unparse(t))
            elif isinstance(t, ast.Subscript) and _is_dict_of(t.value) is not None:
                self._patch(t, f"writes {ast.unparse(t.value)}[...]")
            elif isinstance(t, (ast.Tuple, ast.List)):
                self._targets(t.elts)
            elif isinstance(t, ast.Starred):
                self._targets([t.value])

    def visit_Assign(self, node: ast.Assign) -> None:
        self._targets(node.targets)
        self.generic_visit(node)

    def visit_AugAssign(self, node: ast.AugAssign) -> None:
        self._targets([node.target])
        self.generic_visit(node)

    def visit_AnnAssign(self, node: ast.AnnAssign) -> None:
        self._targets([node.target])
        self.generic_visit(node)

    def visit_For(self, node: ast.For | ast.AsyncFor) -> None:
        self._targets([node.target])
        self.generic_visit(node)

    visit_AsyncFor = visit_For

    def visit_withitem(self, node: ast.withitem) -> None:
        if node.optional_vars is not None:
            self._targets([node.optional_vars])
        self.generic_visit(node)

    def _patch(self, node: ast.expr, what: str) -> None:
        self.report.patching.append(Finding(
            self.relpath, node.lineno, f"{what}: sets attributes mypy cannot see"))

    def visit_Name(self, node: ast.Name) -> None:
        if node.id == "setattr" and isinstance(node.ctx, ast.Load):
            self._patch(node, "setattr")


def _module_names(tree: ast.Module, visitor: _Visitor) -> set[str]:
    """Names (and dotted names) this file binds to modules, for the getattr exemption."""
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname:
                    names.add(a.asname)
                else:
                    parts = a.name.split(".")
                    names.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))
        elif isinstance(node, ast.ImportFrom):
            base = visitor._absolute(node.module, node.level)
            for a in node.names:
                if base and visitor.ix.internal(base) and visitor.ix.exists(f"{base}.{a.name}"):
                    names.add(a.asname or a.name)
    return names


def _comments(src: str) -> Iterator[tuple[int, str]]:
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            yield tok.start[0], tok.string


def _reason(rest: str) -> str:
    """The explanatory comment after a ``# type: ignore[...]`` (tool directives don't count)."""
    for part in rest.split("#")[1:]:
        text = _DIRECTIVE.sub("", part.strip()).strip(" -:;,.")
        if re.search(r"[A-Za-z]{2,}", text):
            return part.strip()
    return ""


def _scan_file(index: _Index, module: str, path: Path, report: Report) -> None:
    rel = index.rel(path)
    try:
        src = path.read_text(encoding="utf-8")
        tree = ast.parse(src, filename=str(path))
    except (SyntaxError, UnicodeDecodeError, ValueError) as e:
        report.parse_errors.append(Finding(rel, getattr(e, "lineno", None) or 1, f"{e}"))
        return
    v = _Visitor(index, module, path, report)
    v.module_names = _module_names(tree, v)
    v.visit(tree)
    try:
        comments = list(_comments(src))
    except (tokenize.TokenError, SyntaxError) as e:
        report.parse_errors.append(Finding(rel, 1, f"tokenize: {e}"))
        return
    for line, comment in comments:
        m = _TYPE_IGNORE.search(comment)
        if m is None:
            continue
        codes = tuple(c.strip() for c in (m.group("codes") or "").split(",") if c.strip())
        ti = TypeIgnore(rel, line, comment.strip(), codes, _reason(comment[m.end():]))
        report.type_ignores.append(ti)
        if (not codes or "attr-defined" in codes) and line in v.attr_assign_lines:
            what = ", ".join(v.attr_assign_lines[line])
            report.patching.append(Finding(
                rel, line, f"`{m.group(0)}` on a line assigning to attribute {what}"))


# ------------------------------------------------------------------------------------ graph


def _sccs(nodes: Sequence[str], edges: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components (iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for start in nodes:
        if start in index:
            continue
        work: list[tuple[str, Iterator[str]]] = [(start, iter(sorted(edges.get(start, ()))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, it = work[-1]
            nxt = next(it, None)
            if nxt is not None:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(edges.get(nxt, ())))))
                elif nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp: list[str] = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == node:
                        break
                out.append(sorted(comp))
    return out


def _shortest_path(edges: dict[str, set[str]], comp: set[str], a: str, b: str) -> list[str]:
    prev: dict[str, str | None] = {a: None}
    todo = deque([a])
    while todo:
        n = todo.popleft()
        if n == b:
            break
        for m in sorted(edges.get(n, ())):
            if m in comp and m not in prev:
                prev[m] = n
                todo.append(m)
    path: list[str] = []
    cur: str | None = b
    while cur is not None:
        path.append(cur)
        cur = prev[cur]
    return path[::-1]


def find_cycles(sites: Iterable[ImportSite]) -> list[Cycle]:
    """Every edge that lies on a cycle, shown in the shortest cycle through it.

    A strongly connected component can hold exponentially many cycles; one shortest cycle per
    edge of the component covers every import that has to go, without listing them all.
    Self-imports (a module naming itself, e.g. in its own lazy table) are not cycles.
    """
    by_edge: dict[tuple[str, str], list[ImportSite]] = defaultdict(list)
    for s in sites:
        if s.source != s.target:
            by_edge[(s.source, s.target)].append(s)
    edges: dict[str, set[str]] = defaultdict(set)
    for a, b in by_edge:
        edges[a].add(b)
    nodes = sorted({n for e in by_edge for n in e})
    seen: set[tuple[str, ...]] = set()
    cycles: list[Cycle] = []
    for comp in _sccs(nodes, edges):
        if len(comp) < 2:
            continue
        members = set(comp)
        for a in comp:
            for b in sorted(edges[a] & members):
                path = [a, *_shortest_path(edges, members, b, a)[:-1]]
                i = path.index(min(path))
                key = tuple(path[i:] + path[:i])
                if key in seen:
                    continue
                seen.add(key)
                hops = zip(key, (*key[1:], key[0]), strict=True)
                cycles.append(Cycle(key, tuple(
                    tuple(sorted(by_edge[h], key=lambda s: (s.path, s.line))) for h in hops)))
    cycles.sort(key=lambda c: (len(c.modules), c.modules))
    return cycles


# ------------------------------------------------------------------------------------ rules


def check_layers(sites: Iterable[ImportSite],
                 rules: Sequence[LayerRule] = LAYER_RULES) -> list[Violation]:
    found: dict[ImportSite, list[str]] = defaultdict(list)
    for s in sites:
        for r in rules:
            if not under(s.source, r.layer) or any(under(s.source, e) for e in r.exempt):
                continue
            if s.internal:
                bad = [f for f in r.forbid if under(s.target, f)
                       and not any(under(s.target, a) for a in r.allow)]
                if bad:
                    found[s].append(f"{r.layer} must not import {bad[0]}")
                if r.only is not None and not under(s.target, r.layer) and not any(
                        under(s.target, o) for o in r.only):
                    found[s].append(f"{r.layer} may import only {', '.join(r.only)}")
            else:
                top = s.target.partition(".")[0]
                if top in r.libs and not (s.in_type_checking
                                          and top in r.libs_ok_if_type_checking):
                    where = (" (allowed only under TYPE_CHECKING)"
                             if top in r.libs_ok_if_type_checking else "")
                    found[s].append(f"{r.layer} must not import {top}{where}")
    return [Violation(s, tuple(dict.fromkeys(msgs)))
            for s, msgs in sorted(found.items(), key=lambda kv: (kv[0].path, kv[0].line))]


def _where_key(f: Finding | TypeIgnore) -> tuple[str, int]:
    return (f.path, f.line)


def scan(root: Path | str, package: str = PACKAGE,
         rules: Sequence[LayerRule] = LAYER_RULES) -> Report:
    """Parse ``root/package/**/*.py`` and run every check."""
    root = Path(root).resolve()
    index = _Index(root, package)
    report = Report(root=root)
    for module, path in sorted(index.files.items()):
        report.modules[module] = index.rel(path)
        _scan_file(index, module, path, report)
    # Cycles: an edge per import site, of every kind, to the module it names.  Importing
    # teleopd.a.b also runs teleopd/a/__init__.py, but that implied edge to the package is not
    # counted (else every submodule importing a sibling would "cycle" through its package's
    # __init__); only a package __init__ that itself imports its submodules shows up.
    report.cycles = find_cycles(
        s for s in report.imports if s.internal and index.module_file(s.target) is not None)
    report.layer_violations = check_layers(report.imports, rules)
    for items in (report.patching, report.string_getattrs, report.type_checking_blocks,
                  report.dynamic_imports, report.parse_errors, report.type_ignores):
        items.sort(key=_where_key)
    return report


# ---------------------------------------------------------------------------------- printing


def describe_statement(sites: Sequence[ImportSite]) -> str:
    s = sites[0]
    if len(sites) == 1:
        return s.describe()
    targets = ", ".join(x.target for x in sites)
    return f"{s.where}: {s.source} -> {targets} ({s.kind}: {'; '.join(x.text for x in sites)})"


def render(report: Report) -> str:
    n_int = len(report.internal_imports)
    out = [f"layer metrics: {report.root / PACKAGE}  ({len(report.modules)} modules, "
           f"{n_int} teleopd import sites)", ""]
    out.append(f"{'metric':<32}{'count':>7}{'max':>7}  status")
    for name, n, mx in report.metrics():
        status = "info" if mx is None else ("FAIL" if n > mx else "ok")
        out.append(f"{name:<32}{n:>7}{'-' if mx is None else mx:>7}  {status}")

    def section(title: str, lines: Sequence[str]) -> None:
        if lines:
            out.extend(["", f"{title} ({len(lines)}):", *(f"  {x}" for x in lines)])

    section("parse errors", [f.describe() for f in report.parse_errors])
    section("import cycles", [c.describe() for c in report.cycles])
    section("layer violations", [v.describe() for v in report.layer_violations])
    section("attribute patching", [f.describe() for f in report.patching])
    section("string getattr/hasattr", [f.describe() for f in report.string_getattrs])
    section("function-local teleopd imports",
            [describe_statement(g) for g in report.local_import_statements])
    section("type: ignore comments", [t.describe() for t in report.type_ignores])
    section("if TYPE_CHECKING: blocks", [f.describe() for f in report.type_checking_blocks])
    section("unresolved teleopd imports", [s.describe() for s in report.unresolved])
    section("dynamic imports (not followed)", [f.describe() for f in report.dynamic_imports])
    out.extend(["", "FAIL" if report.failed else "ok"])
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] in ("-h", "--help"):
        print(__doc__)
        return 0
    root = Path(args[0]) if args else Path(__file__).resolve().parents[1]
    report = scan(root)
    print(render(report))
    return 1 if report.failed else 0


if __name__ == "__main__":
    sys.exit(main())
