"""The package reads as the pipeline: no module imports from a later stage, and imports
sit at the top of a module (optional extras excepted)."""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "tpgen"
# stage order of the pipeline; the root package (tpgen: __version__), errors and util
# are below every stage, the CLI and the pipeline glue above
STAGES = {"tpgen": 0, "tpgen.errors": 0, "tpgen.util": 0, "tpgen.tp": 1, "tpgen.model": 2,
          "tpgen.control": 3, "tpgen.codegen": 4, "tpgen.verify": 5, "tpgen.target": 6,
          "tpgen.pipeline": 7, "tpgen.cli": 8}
OPTIONAL_EXTRAS = {"cvxpy", "unicorn"}
# a core dependency imported where it is used, with the reason
DEFERRED = {"scipy.signal": "0.5 s to import; only multi-input pole placement needs it, "
                            "and `tpgen design` must start in well under 1 s"}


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
    tree = ast.parse(path.read_text())
    top = set(id(n) for n in tree.body)
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in top:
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
