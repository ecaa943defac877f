"""Verify stage: compile a generated module with the system C compiler and load it.

The controller source is compiled *by itself* with the project's flags
(``-std=c99 -O2 -Wall -Wextra -Wconversion -Wpedantic -Werror``; no ``-fwrapv``, which
Python's own build flags would add) into an object that is linked into a cffi extension
(API mode).

The build cache (:func:`tpgen.cbuild.cache_dir`, the shared compile-and-cache helpers
of :mod:`tpgen.cbuild`; ``$TPGEN_CACHE_DIR``) holds each extension under a
name hashed from everything that goes into it (the source bytes, flags, compiler,
Python, cffi), beside a record of its size and SHA-256 (``<name>.json``):

* every source is read once; the bytes hashed for the name are the bytes compiled
  (written into the private build folder), and a module's files are checked against
  its manifest's SHA-256 (:func:`module_files`);
* an entry is verified (size, SHA-256) before it is imported — a truncated or foreign
  ``.so`` is never loaded — and a missing, damaged or unverifiable one is rebuilt;
* a build holds the entry's lock (``<name>.lock``) and runs in a private folder
  ``.build-*`` held by an ``flock`` (:func:`tpgen.util.private_folder`); the ``.so``
  and then its record are renamed into place; the folders of killed builds are
  removed by the next build (:func:`tpgen.util.remove_abandoned`);
* module folders in the cache (plants, SIL variants) are read through
  :func:`cached_module`, which emits them again when they are missing or damaged;
* a cache that cannot be used (not a folder, read-only, full) is one
  :class:`~tpgen.errors.OutputError` naming it and ``TPGEN_CACHE_DIR``.

The same sources also build a stand-alone test harness (``templates/harness.c.j2``)
that runs the step function over a binary file of inputs, for compiler and sanitizer
checks outside the Python process.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cffi
import numpy as np
from numpy.typing import ArrayLike

from ..cbuild import CFLAGS, cache_errors, load_extension
from ..cbuild import compile_c as _compile
from ..errors import BuildError
from ..codegen.manifest import Module, ModuleError
from ..codegen.emit import render_harness
from ..util import scratch_folder

__all__ = ["LoadedModule", "load_module", "compile_check", "module_files", "cached_module",
           "build_harness", "run_harness"]


@dataclass
class LoadedModule:
    """A compiled controller loaded through cffi."""

    name: str
    target: str
    ffi: object
    lib: object
    nx: int
    manifest_dir: Path | None = None
    module: Module | None = None
    integral: bool = False          # step(st, x, r) with an integrator in the state
    ny: int = 0                     # the observer's sensor words (0: no <name>_observe)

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

    def observer(self) -> Callable[[Sequence[int], int, Sequence[int]], tuple[int, ...]]:
        """``observe(xhat_words, u_word, y_words) -> xhat⁺ words``: one call of the
        module's ``<name>_observe`` (dsp; ``ny`` sensor words: encoder count, ADC
        code) on a copy of x̂."""
        xh = self.ffi.new("int32_t[]", self.nx)
        y = self.ffi.new("int32_t[]", max(self.ny, 1))
        fn = getattr(self.lib, f"{self.name}_observe")
        nx, ny = self.nx, self.ny

        def observe(xhat, u, words):
            for j in range(nx):
                xh[j] = xhat[j]
            for j in range(ny):
                y[j] = words[j]
            fn(xh, u, y)
            return tuple(xh[j] for j in range(nx))
        return observe

    def tracker(self) -> Tracker:
        """A controller with integral action over one state: ``step(x, r) -> u``, the
        integrator ``z()`` before the next step, ``bumpless(x, r, u)``."""
        return Tracker(self)

    def run_ref(self, X: ArrayLike, R: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """(u, z before each step) over rows of X (M, nx) and references R (M,): one
        state from init, in C (``<name>_step_batch_ref``)."""
        dt = np.int32 if self.target == "dsp" else np.float64
        X = np.ascontiguousarray(X, dtype=dt)
        R = np.ascontiguousarray(R, dtype=dt)
        U = np.empty(len(X), dtype=dt)
        Z = np.empty(len(X), dtype=dt)
        ct = "int32_t *" if self.target == "dsp" else "double *"
        c = self.ffi.cast
        getattr(self.lib, f"{self.name}_step_batch_ref")(
            c(ct, X.ctypes.data), c(ct, R.ctypes.data), c(ct, U.ctypes.data),
            c(ct, Z.ctypes.data), len(X))
        return U, Z

    def step_batch(self, X: ArrayLike) -> np.ndarray:
        """u for every row of X (M, nx) (int32 words, or doubles for the host target)."""
        dt = np.int32 if self.target == "dsp" else np.float64
        X = np.ascontiguousarray(X, dtype=dt)
        U = np.empty(len(X), dtype=dt)
        ct = "int32_t *" if self.target == "dsp" else "double *"
        getattr(self.lib, f"{self.name}_step_batch")(
            self.ffi.cast(ct, X.ctypes.data), self.ffi.cast(ct, U.ctypes.data), len(X))
        return U


class Tracker:
    """One state of a loaded controller with integral action (:meth:`LoadedModule.tracker`)."""

    def __init__(self, m: LoadedModule) -> None:
        self._st = m.new_state()
        ctype = "int32_t[]" if m.target == "dsp" else "double[]"
        self._x = m.ffi.new(ctype, m.nx)
        self._r = m.ffi.new(ctype, 1)
        self._fn = getattr(m.lib, f"{m.name}_step")
        self._bump = getattr(m.lib, f"{m.name}_bumpless")
        self._nx = m.nx

    def _load(self, x: Sequence, r: Sequence) -> None:
        for j in range(self._nx):
            self._x[j] = x[j]
        self._r[0] = r[0]

    def step(self, x: Sequence, r: Sequence) -> int | float:
        self._load(x, r)
        return self._fn(self._st, self._x, self._r)

    def z(self) -> int | float:
        return self._st.z

    def bumpless(self, x: Sequence, r: Sequence, u: int | float) -> None:
        self._load(x, r)
        self._bump(self._st, self._x, self._r, u)


def cached_module(folder: str | os.PathLike[str], target: str,
                  emit: Callable[[Path], object],
                  accept: Callable[[Module], bool] | None = None) -> Module:
    """A module folder of the build cache, validated by :meth:`Module.from_dir`.

    When it is missing or damaged (a ModuleError: an empty or truncated manifest, an
    edited or truncated file) or ``accept(module)`` is false, ``emit(folder)`` writes
    it again (an emit with ``force``: :func:`tpgen.util.publish_files` switches it under
    the folder's lock, so concurrent cold runs each write the same complete module).
    """
    folder = Path(folder)
    try:
        m = Module.from_dir(folder, target=target)
        if accept is None or accept(m):
            return m
    except ModuleError:
        pass
    with cache_errors():
        folder.parent.mkdir(parents=True, exist_ok=True)
        emit(folder)
    return Module.from_dir(folder, target=target)


def compile_check(module_dir: str | os.PathLike[str], cc: str = "gcc",
                  extra: Sequence[str] = ("-Wsign-conversion",)) -> None:
    """Compile the module's source with ``CFLAGS`` (+ ``extra``); raise BuildError."""
    m = Module.from_dir(module_dir, target=("dsp", "host"))
    with scratch_folder("tpgen-cc-") as tmp:
        _compile(cc, [*CFLAGS, *extra, "-c", str(m.c_file), "-o", str(Path(tmp) / "m.o")])


def _decls(name: str, target: str, nx: int, integral: bool = False, ny: int = 0) -> str:
    w = "int32_t" if target == "dsp" else "double"
    obs = (f"void {name}_observe(int32_t xhat[{nx}], int32_t u, const int32_t y[{ny}]);\n"
           if ny else "")
    if not integral:
        return obs + (f"typedef struct {{ ...; }} {name}_state_t;\n"
                f"void {name}_init({name}_state_t *st);\n"
                f"{w} {name}_step({name}_state_t *st, const {w} x[{nx}]);\n"
                f"void {name}_step_batch(const {w} *x, {w} *u, size_t n);\n")
    return obs + (f"typedef struct {{ {w} z; ...; }} {name}_state_t;\n"
            f"void {name}_init({name}_state_t *st);\n"
            f"{w} {name}_step({name}_state_t *st, const {w} x[{nx}], const {w} r[1]);\n"
            f"void {name}_bumpless({name}_state_t *st, const {w} x[{nx}], const {w} r[1], "
            f"{w} u);\n"
            f"void {name}_step_batch_ref(const {w} *x, const {w} *r, {w} *u, {w} *z, "
            f"size_t n);\n")


def _batch_source(name: str, target: str, integral: bool = False) -> str:
    w = "int32_t" if target == "dsp" else "double"
    n_up = name.upper()
    if not integral:
        return (f'#include "{name}.h"\n#include <stddef.h>\n'
                f"void {name}_step_batch(const {w} *x, {w} *u, size_t n) {{\n"
                f"    {name}_state_t st; size_t k;\n    {name}_init(&st);\n"
                f"    for (k = 0; k < n; ++k) u[k] = {name}_step(&st, x + k * {n_up}_NX);\n}}\n")
    return (f'#include "{name}.h"\n#include <stddef.h>\n'
            f"void {name}_step_batch_ref(const {w} *x, const {w} *r, {w} *u, {w} *z, "
            f"size_t n) {{\n"
            f"    {name}_state_t st; size_t k;\n    {name}_init(&st);\n"
            f"    for (k = 0; k < n; ++k) {{ z[k] = st.z; "
            f"u[k] = {name}_step(&st, x + k * {n_up}_NX, r + k); }}\n}}\n")


def module_files(m: Module) -> dict[str, bytes]:
    """The module's ``.c`` and ``.h`` (name → bytes), each read once, and checked
    against the manifest's SHA-256 (a generated module; a hand-written one lists no
    files): what is compiled is exactly what was checked, even if the folder is
    switched meanwhile.

    Raises
    ------
    ModuleError
        A file is missing, not listed by a manifest that lists files, or differs
        from the manifest's SHA-256.
    """
    out = {}
    for p in (m.c_file, m.h_file):
        try:
            data = p.read_bytes()
        except OSError:
            raise ModuleError(str(p), "missing: the module is incomplete") from None
        want = m.files.get(p.name)
        if m.files and want is None:
            raise ModuleError(str(p), "is not listed in the manifest's 'files'")
        if want is not None and hashlib.sha256(data).hexdigest() != want:
            raise ModuleError(str(p), "edited since tpgen wrote it (its SHA-256 differs "
                              "from the manifest's): emit the module again")
        out[p.name] = data
    return out


def load_module(module_dir: str | os.PathLike[str] | Module, *,
                cc: str = "gcc") -> LoadedModule:
    """Compile (or reuse from the cache) and import a generated module through cffi
    (a folder, or a :class:`Module` already validated)."""
    m = (module_dir if isinstance(module_dir, Module)
         else Module.from_dir(module_dir, target=("dsp", "host")))
    if m.target not in (None, "dsp", "host"):
        raise ModuleError(str(m.dir), f"module target is {m.target!r}, need 'dsp' or 'host'")
    target = m.target or "dsp"
    files = module_files(m)
    integral = m.integral
    ny = 0 if m.observer is None else m.observer.ny
    mod = load_extension(f"{m.name}_{target}", [(m.c_file.name, files[m.c_file.name])],
                         [(m.h_file.name, files[m.h_file.name])],
                         _decls(m.name, target, m.nx, integral, ny),
                         _batch_source(m.name, target, integral), cc=cc)
    return LoadedModule(name=m.name, target=target, ffi=mod.ffi, lib=mod.lib,
                        nx=m.nx, manifest_dir=m.dir, module=m,
                        integral=integral, ny=ny)


# -- stand-alone harness (compiler and sanitizer checks) --------------------------------

def build_harness(module_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str], *,
                  cc: str = "gcc", extra: Sequence[str] = ()) -> Path:
    """Build the test harness executable for a dsp module; returns its path."""

    m = Module.from_dir(module_dir, target="dsp")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    h = out / "harness.c"
    h.write_bytes(render_harness(m.to_dict()))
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
