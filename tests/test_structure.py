"""The package reads as the pipeline: no module imports from a later stage, and imports
sit at the top of a module (optional extras and the CLI's per-command stage imports
excepted); every public function has type hints; ``tpgen --help`` and ``tpgen design``
import only what they use."""

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "tpgen"
# stage order of the pipeline; the root package (tpgen: __version__), errors, util and
# cbuild (compile C, cached) are below every stage, the CLI and the pipeline glue above
STAGES = {"tpgen": 0, "tpgen.errors": 0, "tpgen.util": 0, "tpgen.cbuild": 0, "tpgen.tp": 1,
          "tpgen.model": 2,
          "tpgen.control": 3, "tpgen.codegen": 4, "tpgen.verify": 5, "tpgen.target": 6,
          "tpgen.pipeline": 7, "tpgen.report": 8, "tpgen.cli": 9}
# the optional extras' packages: imported inside the function that needs them
OPTIONAL_EXTRAS = {"cvxpy", "unicorn", "matplotlib", "control", "serial", "pyocd", "dask",
                   "distributed"}
# modules whose functions import tpgen's own stage modules when they run, with the reason
LAZY_STAGES = {"tpgen.cli": "a command's stage modules are imported when that command runs "
                            "(its _cmd_/_args_ functions): `tpgen --help` imports no stage, "
                            "`tpgen design` no verify or target module"}
# a core dependency imported where it is used, with the reason
DEFERRED = {"scipy.signal": "0.5 s to import; only multi-input pole placement needs it, "
                            "and `tpgen design` must start in well under 1 s",
            "scipy.integrate": "0.3 s to import (it pulls scipy.optimize and scipy.special); "
                               "only the continuous (LSODA) runs need it, not design/emit"}


def _modules():
    for p in sorted(PKG.rglob("*.py")):
        parts = p.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        yield p, name, parts[-1] == "__init__"


def _stage(name: str) -> int:
    best = None
    for prefix, s in STAGES.items():
        if name == prefix or name.startswith(prefix + "."):
            if best is None or len(prefix) > len(best[0]):
                best = (prefix, s)
    assert best is not None, f"{name} belongs to no stage"
    return best[1]


def _is_type_checking(node: ast.AST) -> bool:
    """``if TYPE_CHECKING:`` (or ``typing.TYPE_CHECKING``), without an else branch."""
    return (isinstance(node, ast.If) and not node.orelse and (
        (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING")
        or (isinstance(node.test, ast.Attribute) and node.test.attr == "TYPE_CHECKING")))


def _imports(path: Path, name: str, is_pkg: bool):
    tree = ast.parse(path.read_text())
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                mod = ".".join(base[:len(base) - node.level + 1] + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod] if node.module else [f"{mod}.{a.name}" for a in node.names]
            for t in targets:
                yield node, t
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield node, a.name


@pytest.mark.parametrize("path,name,is_pkg", list(_modules()), ids=lambda v: str(v))
def test_no_import_from_a_later_stage(path, name, is_pkg):
    if name == "tpgen":
        return                       # the package facade re-exports the TP transform
    own = _stage(name)
    for node, target in _imports(path, name, is_pkg):
        if target.split(".")[0] != "tpgen" or target == "tpgen":
            continue
        assert _stage(target) <= own, (f"{name} (stage {own}) imports {target} "
                                       f"(stage {_stage(target)}), line {node.lineno}")


@pytest.mark.parametrize("path,name,is_pkg", list(_modules()), ids=lambda v: str(v))
def test_imports_at_the_top(path, name, is_pkg):
    # an `if TYPE_CHECKING:` block at the top level is the top of the module too: its
    # imports are for annotations only (never executed). They still obey the stage rule
    # (test_no_import_from_a_later_stage walks them like any other import).
    tree = ast.parse(path.read_text())
    top = set(id(n) for n in tree.body)
    top |= {id(n) for blk in tree.body if _is_type_checking(blk) for n in blk.body}
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in top:
            if name in LAZY_STAGES and isinstance(node, ast.ImportFrom) and node.level:
                continue                     # a stage of tpgen, imported by its command
            mods = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""]
            assert all(m.split(".")[0] in OPTIONAL_EXTRAS or m in DEFERRED for m in mods), \
                f"{name}: import inside a function or block, line {node.lineno}"


def test_the_stage_table_catches_a_backward_import(tmp_path):
    # the check itself: a codegen module importing from verify is reported
    bad = tmp_path / "tpgen" / "codegen" / "x.py"
    bad.parent.mkdir(parents=True)
    bad.write_text("from ..verify.sil import run_sil\n")
    (node, target), = list(_imports(bad, "tpgen.codegen.x", False))
    assert target == "tpgen.verify.sil" and _stage(target) > _stage("tpgen.codegen.x")


def test_a_type_checking_import_is_at_the_top(tmp_path):
    # the check itself: imports for annotations only, in a top-level TYPE_CHECKING block
    src = ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
           "    from .fixedpoint import FixedPointPlan\n")
    tree = ast.parse(src)
    assert _is_type_checking(tree.body[1])
    assert not _is_type_checking(ast.parse("if x:\n    import os\n").body[0])


# -- type hints ------------------------------------------------------------------------

# Public functions allowed to lack complete hints ("module.qualname"): none.
ANNOTATION_GAPS: set = set()


def _public_functions(tree: ast.Module):
    """(qualname, node, is_method) of every public function: module-level functions and
    methods of classes at any depth (of private classes too), whose name does not start
    with ``_``. Closures inside functions are not public."""
    def walk(body, prefix, in_class):
        for node in body:
            if isinstance(node, ast.ClassDef):
                yield from walk(node.body, f"{prefix}{node.name}.", True)
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if not node.name.startswith("_"):
                    yield f"{prefix}{node.name}", node, in_class
    yield from walk(tree.body, "", False)


def _missing_hints(node: ast.FunctionDef, is_method: bool) -> list[str]:
    """The parameters (and ``return``) of a function without an annotation; the first
    parameter of a method (self, cls) needs none, unless it is a staticmethod."""
    a = node.args
    params = a.posonlyargs + a.args
    static = any(isinstance(d, ast.Name) and d.id == "staticmethod"
                 for d in node.decorator_list)
    if is_method and not static and params:
        params = params[1:]
    params = params + ([a.vararg] if a.vararg else []) + a.kwonlyargs + \
        ([a.kwarg] if a.kwarg else [])
    missing = [p.arg for p in params if p.annotation is None]
    return missing + (["return"] if node.returns is None else [])


@pytest.mark.parametrize("path,name,is_pkg", list(_modules()), ids=lambda v: str(v))
def test_public_functions_have_type_hints(path, name, is_pkg):
    tree = ast.parse(path.read_text())
    gaps = []
    for qual, node, is_method in _public_functions(tree):
        missing = _missing_hints(node, is_method)
        if missing and f"{name}.{qual}" not in ANNOTATION_GAPS:
            gaps.append(f"{qual} (line {node.lineno}): {', '.join(missing)}")
    assert not gaps, f"{name}: public functions without type hints: " + "; ".join(gaps)
    # hints are never evaluated at import (so TYPE_CHECKING-only names in them are fine)
    has_hints = any((isinstance(n, ast.arg) and n.annotation is not None)
                    or (isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.returns)
                    or isinstance(n, ast.AnnAssign) for n in ast.walk(tree))
    future = any(isinstance(n, ast.ImportFrom) and n.module == "__future__"
                 and any(a.name == "annotations" for a in n.names) for n in tree.body)
    assert future or not has_hints, \
        f"{name}: type hints without `from __future__ import annotations`"


def test_the_hint_check_catches_a_missing_hint():
    # the check itself: a bare parameter, a missing return, a method's self, a closure
    tree = ast.parse("def f(a: int, b, *c, d=1, **e) -> int:\n"
                     "    def inner(x):\n        return x\n"
                     "    return a\n"
                     "class _C:\n    def m(self, x: int):\n        pass\n"
                     "    @staticmethod\n    def s(x: int) -> None:\n        pass\n"
                     "    @classmethod\n    def k(cls) -> None:\n        pass\n"
                     "    def _private(self, x):\n        pass\n")
    found = {q: _missing_hints(n, m) for q, n, m in _public_functions(tree)}
    assert found == {"f": ["b", "c", "d", "e"], "_C.m": ["return"], "_C.s": [],
                     "_C.k": []}


def _imported_by(code: str) -> set[str]:
    """The modules a fresh interpreter has imported after running ``code``."""
    import subprocess
    import sys
    end = "\nimport sys\nprint(' '.join(sys.modules))"
    return set(subprocess.run([sys.executable, "-c", code + end], capture_output=True,
                              text=True, check=True, cwd=PKG.parent).stdout.split())


def test_the_cli_imports_a_command_s_stages_only_when_it_runs():
    # `tpgen --help` declares no command's arguments: no stage, no scipy
    base = _imported_by("import tpgen.cli\ntpgen.cli._parser(None)")
    assert {m for m in base if m.startswith("tpgen")} == {"tpgen", "tpgen.cli",
                                                          "tpgen._blas", "tpgen.errors"}
    assert "scipy" not in base
    # a command's arguments import what they name (emit: --unsafe-unstable-plant's flag)
    emit = _imported_by("import tpgen.cli\ntpgen.cli._parser('emit')")
    assert "tpgen.control.plantloop" in emit and "tpgen.verify.sil" not in emit
    design = _imported_by("import tpgen.cli\ntpgen.cli._parser('design').parse_args("
                          "['design'])")
    assert {m for m in design if m.startswith("tpgen")} == {"tpgen", "tpgen.cli",
                                                            "tpgen._blas", "tpgen.errors"}


def test_the_cli_runs_blas_on_one_thread_unless_told_otherwise():
    """tpgen/_blas.py sets the thread variables before numpy loads; a user's own
    setting is kept."""
    code = ("import os, tpgen.cli, numpy\n"
            "print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['OMP_NUM_THREADS'])")
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    assert out == ["1", "1"]
    env["OPENBLAS_NUM_THREADS"] = "2"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    assert out == ["2", "1"]


#: the stage each package's module docstrings name first ("Verify stage: ..."); a module
#: below or above every stage names what it is instead
STAGE_NAMES = {"tpgen.tp": ("TP transform stage",),
               "tpgen.model": ("Friction/servo model stage", "Config stage"),
               "tpgen.control": ("Design stage", "Simulate stage"),
               "tpgen.codegen": ("Fixed-point plan stage", "Emit stage"),
               "tpgen.verify": ("Verify stage",), "tpgen.target": ("Target stage",),
               "tpgen.report": ("Report stage",)}


@pytest.mark.parametrize("path,name", [(p, n) for p, n, pkg in _modules()
                                       if not pkg and n.rsplit(".", 1)[0] in STAGE_NAMES],
                         ids=lambda v: v if isinstance(v, str) else "")
def test_a_module_docstring_names_its_stage(path, name):
    first = (ast.get_docstring(ast.parse(path.read_text())) or "").splitlines()[0]
    assert first.startswith(STAGE_NAMES[name.rsplit(".", 1)[0]]), first
