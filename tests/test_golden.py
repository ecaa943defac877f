"""Every generated file of the preset and of examples/small_servo.toml is byte-identical
to its golden copy in tests/golden (apart from the generator version); the manifests are
equal as JSON, floats to 1e-9 relative or 1e-12 absolute: the design's data in them
(the SVD's weights, the TP error, the gains) moves by ~1e-12 with the BLAS kernel, which
is not a change (tests/test_golden_blas.py runs this under several kernels)."""

import json
import re

import pytest

from .conftest import GOLDEN, GOLDEN_CONFIGS, emit_golden
from tpgen.codegen.manifest import seal_ok

_VERSION = re.compile(rb"tpgen \d+\.\d+\.\d+\S*")


def _files(root):
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def _same(a, b, where):
    if isinstance(a, float) or isinstance(b, float):
        assert b == pytest.approx(a, rel=1e-9, abs=1e-12), where
    elif isinstance(a, dict):
        assert sorted(a) == sorted(b), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


@pytest.mark.parametrize("which", sorted(GOLDEN_CONFIGS))
def test_generated_files_match_the_golden_copies(tmp_path, which):
    new = emit_golden(tmp_path, which)
    old = GOLDEN / which
    assert _files(new) == _files(old)
    for rel in _files(old):
        a, b = (old / rel).read_bytes(), (new / rel).read_bytes()
        if rel.name == "manifest.json":
            ma, mb = json.loads(a), json.loads(b)
            assert seal_ok(mb) is True, rel          # sealed (golden copies predate it)
            for m in (ma, mb):
                m.pop("generator_version")
                m.pop("manifest_sha256", None)       # a hash of the version, too
            _same(ma, mb, str(rel))
        else:
            assert _VERSION.sub(b"tpgen V", a) == _VERSION.sub(b"tpgen V", b), rel
