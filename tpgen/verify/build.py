"""Verify stage: compile a generated module with the system C compiler and load it.

The controller source is compiled *by itself* with the project's flags
(``-std=c99 -O2 -Wall -Wextra -Wconversion -Wpedantic -Werror``; no ``-fwrapv``, which
Python's own build flags would add) into an object that is linked into a cffi extension
(API mode). The extension is cached under a name hashed from the sources, flags,
compiler and Python, so a rebuilt module never shadows a stale one; builds run in a
private temporary folder and are renamed into the cache atomically under a file lock,
so tests running in parallel are safe.

The same sources also build a stand-alone test harness (``templates/harness.c.j2``)
that runs the step function over a binary file of inputs, for compiler and sanitizer
checks outside the Python process.
"""

from __future__ import annotations

import fcntl
import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Callable, Sequence

import cffi
import numpy as np
from numpy.typing import ArrayLike

from ..errors import BuildError
from ..codegen.manifest import Module
from ..codegen.emit import render_harness

__all__ = ["CFLAGS", "BuildError", "LoadedModule", "load_module", "load_extension",
           "compile_check",
           "build_harness", "run_harness", "cache_dir"]

CFLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Wconversion", "-Wpedantic", "-Werror")


@dataclass
class LoadedModule:
    """A compiled controller loaded through cffi."""

    name: str
    target: str
    ffi: object
    lib: object
    manifest: dict
    nx: int
    manifest_dir: Path | None = None
    module: Module | None = None

    def new_state(self) -> cffi.FFI.CData:
        st = self.ffi.new(f"{self.name}_state_t *")
        getattr(self.lib, f"{self.name}_init")(st)
        return st

    def stepper(self) -> (Callable[[Sequence[int]], int]
                          | Callable[[Sequence[float]], float]):
        """A fast ``step(x_words) -> u`` closure over one controller state (int32 words
        for the dsp target, doubles for the host target)."""
        st = self.new_state()
        ctype = "int32_t[]" if self.target == "dsp" else "double[]"
        buf = self.ffi.new(ctype, self.nx)
        fn = getattr(self.lib, f"{self.name}_step")

        def step(x):
            for j in range(self.nx):
                buf[j] = x[j]
            return fn(st, buf)
        return step

    def step_batch(self, X: ArrayLike) -> np.ndarray:
        """u for every row of X (M, nx) (int32 words, or doubles for the host target)."""
        dt = np.int32 if self.target == "dsp" else np.float64
        X = np.ascontiguousarray(X, dtype=dt)
        U = np.empty(len(X), dtype=dt)
        ct = "int32_t *" if self.target == "dsp" else "double *"
        getattr(self.lib, f"{self.name}_step_batch")(
            self.ffi.cast(ct, X.ctypes.data), self.ffi.cast(ct, U.ctypes.data), len(X))
        return U


def cache_dir() -> Path:
    """``$TPGEN_CACHE_DIR``, else ``$XDG_CACHE_HOME/tpgen`` (``~/.cache/tpgen``)."""
    env = os.environ.get("TPGEN_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "tpgen"


def _cc_version(cc: str) -> str:
    try:
        return subprocess.run([cc, "--version"], capture_output=True, text=True,
                              check=True).stdout.splitlines()[0]
    except (OSError, subprocess.CalledProcessError):
        raise BuildError(f"C compiler {cc!r} not found") from None


def _compile(cc, args, cwd=None):
    r = subprocess.run([cc, *args], capture_output=True, text=True, cwd=cwd)
    if r.returncode != 0:
        lines = [ln for ln in (r.stderr or r.stdout).splitlines() if "error" in ln]
        raise BuildError((lines[0] if lines else r.stderr.strip()[:500]) or "compile failed")
    return r


def compile_check(module_dir: str | os.PathLike[str], cc: str = "gcc",
                  extra: Sequence[str] = ("-Wsign-conversion",)) -> None:
    """Compile the module's source with ``CFLAGS`` (+ ``extra``); raise BuildError."""
    m = Module.from_dir(module_dir, target=("dsp", "host"))
    with tempfile.TemporaryDirectory() as tmp:
        _compile(cc, [*CFLAGS, *extra, "-c", str(m.c_file), "-o", str(Path(tmp) / "m.o")])


def _decls(name: str, target: str, nx: int) -> str:
    w = "int32_t" if target == "dsp" else "double"
    return (f"typedef struct {{ ...; }} {name}_state_t;\n"
            f"void {name}_init({name}_state_t *st);\n"
            f"{w} {name}_step({name}_state_t *st, const {w} x[{nx}]);\n"
            f"void {name}_step_batch(const {w} *x, {w} *u, size_t n);\n")


def _batch_source(name: str, target: str) -> str:
    w = "int32_t" if target == "dsp" else "double"
    n_up = name.upper()
    return (f'#include "{name}.h"\n#include <stddef.h>\n'
            f"void {name}_step_batch(const {w} *x, {w} *u, size_t n) {{\n"
            f"    {name}_state_t st; size_t k;\n    {name}_init(&st);\n"
            f"    for (k = 0; k < n; ++k) u[k] = {name}_step(&st, x + k * {n_up}_NX);\n}}\n")


def load_module(module_dir: str | os.PathLike[str], *, cc: str = "gcc") -> LoadedModule:
    """Compile (or reuse from the cache) and import a generated module through cffi."""
    m = Module.from_dir(module_dir, target=("dsp", "host"))
    target = m.target or "dsp"
    mod = load_extension(f"{m.name}_{target}", [m.c_file], [m.h_file],
                         _decls(m.name, target, m.nx), _batch_source(m.name, target), cc=cc)
    return LoadedModule(name=m.name, target=target, ffi=mod.ffi, lib=mod.lib,
                        manifest=m.raw, nx=m.nx, manifest_dir=Path(module_dir), module=m)


def load_extension(tag: str, sources: Sequence[str | os.PathLike[str]],
                   headers: Sequence[str | os.PathLike[str]], cdef: str, glue: str, *,
                   cc: str = "gcc", flags: Sequence[str] | None = None,
                   libraries: Sequence[str] = ()) -> ModuleType:
    """Build (or reuse) a cffi API-mode extension from C sources compiled with ``flags``.

    Every source is compiled separately with ``flags`` (default ``CFLAGS``) into an
    object; ``glue`` is the cffi wrapper's own source (compiled with Python's flags).
    The extension's name is a hash of everything that goes into it.
    """
    flags = list(CFLAGS if flags is None else flags) + ["-fPIC"]
    key = hashlib.sha256()
    for part in ([Path(f).read_bytes() for f in sources] + [Path(h).read_bytes() for h in headers]
                 + [" ".join(flags).encode(), _cc_version(cc).encode(), sys.version.encode(),
                    cffi.__version__.encode(), glue.encode(), cdef.encode(),
                    " ".join(libraries).encode()]):
        key.update(part)
        key.update(b"\0")
    modname = f"_tpgen_{tag}_{key.hexdigest()[:16]}"
    cdir = cache_dir()
    cdir.mkdir(parents=True, exist_ok=True)
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    so = cdir / (modname + suffix)
    if not so.exists():
        with open(cdir / f"{modname}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not so.exists():
                _build_extension(modname, so, sources, headers, cdef, glue, flags, cc,
                                 libraries)
    spec = importlib.util.spec_from_file_location(modname, so)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _build_extension(modname, so, sources, headers, cdef, glue, flags, cc, libraries):
    with tempfile.TemporaryDirectory(dir=so.parent, prefix=".build-") as tmp:
        tmp = Path(tmp)
        for f in list(sources) + list(headers):
            shutil.copy(f, tmp / Path(f).name)
        objs = []
        for f in sources:
            obj = tmp / (Path(f).stem + ".o")
            _compile(cc, [*flags, "-c", Path(f).name, "-o", obj.name], cwd=tmp)
            objs.append(str(obj))
        ffi = cffi.FFI()
        ffi.cdef(cdef)
        ffi.set_source(modname, glue, include_dirs=[str(tmp)], extra_objects=objs,
                       libraries=list(libraries))
        out = ffi.compile(tmpdir=str(tmp), verbose=False)
        os.replace(out, so)


# -- stand-alone harness (compiler and sanitizer checks) --------------------------------

def build_harness(module_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str], *,
                  cc: str = "gcc", extra: Sequence[str] = ()) -> Path:
    """Build the test harness executable for a dsp module; returns its path."""

    m = Module.from_dir(module_dir, target="dsp")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    h = out / "harness.c"
    h.write_bytes(render_harness(m.raw))
    exe = out / "harness"
    _compile(cc, [*CFLAGS, *extra, "-I", str(m.dir), str(m.c_file), str(h), "-o", str(exe)])
    return exe


def run_harness(exe: str | os.PathLike[str], X: ArrayLike) -> np.ndarray:
    """Run the harness on input words X (M, nx); returns u (M,) int32."""
    X = np.ascontiguousarray(X, dtype="<i4")
    r = subprocess.run([str(exe)], input=X.tobytes(), capture_output=True, check=False)
    if r.returncode != 0:
        raise BuildError(f"harness failed (status {r.returncode}): "
                         f"{r.stderr.decode(errors='replace')[:2000]}")
    if r.stderr:
        raise BuildError(f"harness reported: {r.stderr.decode(errors='replace')[:2000]}")
    return np.frombuffer(r.stdout, dtype="<i4").copy()
