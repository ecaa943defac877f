"""Verify stage: compile a generated module with the system C compiler and load it.

The controller source is compiled *by itself* with the project's flags
(``-std=c99 -O2 -Wall -Wextra -Wconversion -Wpedantic -Werror``; no ``-fwrapv``, which
Python's own build flags would add) into an object that is linked into a cffi extension
(API mode).

The build cache (:func:`cache_dir`; ``$TPGEN_CACHE_DIR``) holds each extension under a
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

import contextlib
import errno
import hashlib
import importlib.util
import json
import os
import stat
import subprocess
import sys
import sysconfig
import tempfile
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Callable, Iterator, Sequence, Union

import cffi
import numpy as np
from numpy.typing import ArrayLike

from ..errors import BuildError, OutputError
from ..codegen.manifest import Module, ModuleError
from ..codegen.emit import render_harness
from ..util import (LOCK_TIMEOUT_S, failpoint, flock_wait, install_file, private_folder,
                    remove_abandoned)

__all__ = ["CFLAGS", "BuildError", "LoadedModule", "load_module", "load_extension",
           "compile_check", "module_files", "cached_module", "cache_errors", "CACHE_KEY",
           "build_harness", "run_harness", "cache_dir"]

CACHE_KEY = "TPGEN_CACHE_DIR"       # what a cache error names
BUILD_PREFIX = ".build-"            # private build folders in the cache
#: a source: a path (read once here) or ``(file name, bytes)`` already read
Source = Union[str, "os.PathLike[str]", tuple[str, bytes]]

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
    integral: bool = False          # step(st, x, r) with an integrator in the state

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


def cache_dir() -> Path:
    """``$TPGEN_CACHE_DIR``, else ``$XDG_CACHE_HOME/tpgen`` (``~/.cache/tpgen``), as an
    absolute path (the builds change folders)."""
    env = os.environ.get("TPGEN_CACHE_DIR")
    if env:
        return Path(env).absolute()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return (Path(base) / "tpgen").absolute()


def _unusable(cdir: Path, detail: str) -> OutputError:
    return OutputError(CACHE_KEY, f"the build cache {cdir} cannot be used ({detail}); "
                       f"set {CACHE_KEY} to a writable folder")


@contextlib.contextmanager
def cache_errors() -> Iterator[Path]:
    """Run a write into the build cache (yields :func:`cache_dir`, created): an OSError
    or OutputError inside becomes one OutputError naming the cache and TPGEN_CACHE_DIR
    (a BuildError or ModuleError passes unchanged)."""
    cdir = cache_dir()
    try:
        try:
            cdir.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise NotADirectoryError(errno.ENOTDIR, "not a folder", str(cdir)) from None
        yield cdir
    except OutputError as exc:
        if exc.key == CACHE_KEY:
            raise
        raise _unusable(cdir, exc.message) from None
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        raise _unusable(cdir, f"{where}{exc.strerror or exc}") from None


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


def _cc_version(cc: str) -> str:
    try:
        return subprocess.run([cc, "--version"], capture_output=True, text=True,
                              check=True).stdout.splitlines()[0]
    except (OSError, subprocess.CalledProcessError, IndexError):
        raise BuildError(f"C compiler {cc!r} not found") from None


def _compile(cc, args, cwd=None):
    try:
        r = subprocess.run([cc, *args], capture_output=True, text=True, cwd=cwd)
    except OSError as exc:
        raise BuildError(f"C compiler {cc!r} cannot run: {exc.strerror or exc}") from None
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


def _decls(name: str, target: str, nx: int, integral: bool = False) -> str:
    w = "int32_t" if target == "dsp" else "double"
    if not integral:
        return (f"typedef struct {{ ...; }} {name}_state_t;\n"
                f"void {name}_init({name}_state_t *st);\n"
                f"{w} {name}_step({name}_state_t *st, const {w} x[{nx}]);\n"
                f"void {name}_step_batch(const {w} *x, {w} *u, size_t n);\n")
    return (f"typedef struct {{ {w} z; ...; }} {name}_state_t;\n"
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
    integral = "integrator" in m.raw
    mod = load_extension(f"{m.name}_{target}", [(m.c_file.name, files[m.c_file.name])],
                         [(m.h_file.name, files[m.h_file.name])],
                         _decls(m.name, target, m.nx, integral),
                         _batch_source(m.name, target, integral), cc=cc)
    return LoadedModule(name=m.name, target=target, ffi=mod.ffi, lib=mod.lib,
                        manifest=m.raw, nx=m.nx, manifest_dir=m.dir, module=m,
                        integral=integral)


def _read_sources(items: Sequence[Source]) -> list[tuple[str, bytes]]:
    out = []
    for it in items:
        if isinstance(it, tuple):
            name, data = it
        else:
            try:
                name, data = Path(it).name, Path(it).read_bytes()
            except OSError as exc:
                raise BuildError(f"cannot read {it}: {exc.strerror or exc}") from None
        if Path(name).name != name or name.startswith("."):
            raise BuildError(f"source name {name!r} must be a plain file name")
        out.append((name, bytes(data)))
    return out


def load_extension(tag: str, sources: Sequence[Source], headers: Sequence[Source],
                   cdef: str, glue: str, *, cc: str = "gcc",
                   flags: Sequence[str] | None = None,
                   libraries: Sequence[str] = ()) -> ModuleType:
    """Build (or reuse) a cffi API-mode extension from C sources compiled with ``flags``.

    Every source is compiled separately with ``flags`` (default ``CFLAGS``) into an
    object; ``glue`` is the cffi wrapper's own source (compiled with Python's flags).
    A source or header is a path (read once, here) or ``(file name, bytes)``. The
    extension's name is a hash of everything that goes into it; the cached entry is
    verified (size and SHA-256 of its record) before it is imported and rebuilt when it
    does not verify.

    Raises
    ------
    BuildError
        The compiler is missing or rejects a source (its first error line).
    OutputError
        The cache cannot be used (``TPGEN_CACHE_DIR``).
    """
    flags = list(CFLAGS if flags is None else flags) + ["-fPIC"]
    srcs, hdrs = _read_sources(sources), _read_sources(headers)
    names = [n for n, _ in srcs + hdrs]
    if len(set(names)) != len(names):
        raise BuildError(f"two sources of one extension share a file name: {names}")
    key = hashlib.sha256()
    for part in ([n.encode() + b"\0" + b for n, b in srcs] + [b"--"]
                 + [n.encode() + b"\0" + b for n, b in hdrs]
                 + [" ".join(flags).encode(), _cc_version(cc).encode(), sys.version.encode(),
                    cffi.__version__.encode(), glue.encode(), cdef.encode(),
                    " ".join(libraries).encode()]):
        key.update(len(part).to_bytes(8, "little"))
        key.update(part)
    modname = f"_tpgen_{tag}_{key.hexdigest()[:16]}"
    cdir = cache_dir()
    so = cdir / (modname + (sysconfig.get_config_var("EXT_SUFFIX") or ".so"))
    record = cdir / f"{modname}.json"
    if not _verified(so, record):
        with cache_errors() as cdir, _file_lock(cdir / f"{modname}.lock"):
            if not _verified(so, record):        # not rebuilt by another run meanwhile
                remove_abandoned(cdir, BUILD_PREFIX)
                _build_extension(modname, so, record, srcs, hdrs, cdef, glue, flags, cc,
                                 libraries)
    return _import(modname, so)


def _verified(so: Path, record: Path) -> bool:
    """Whether the cached ``so`` is the file its record describes (name, size, SHA-256)."""
    try:
        rec = json.loads(record.read_bytes())
        st = os.stat(so)
        if (rec["file"] != so.name or not stat.S_ISREG(st.st_mode)
                or st.st_size != int(rec["size"])):
            return False
        return hashlib.sha256(so.read_bytes()).hexdigest() == rec["sha256"]
    except (OSError, ValueError, KeyError, TypeError):
        return False


@contextlib.contextmanager
def _file_lock(path: Path, timeout: float = LOCK_TIMEOUT_S) -> Iterator[None]:
    """An exclusive ``flock`` on the (kept) lock file ``path``."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        flock_wait(fd, timeout=timeout,
                   timed_out=lambda: OutputError(CACHE_KEY, f"{path} is held by another "
                                                 f"tpgen run for more than {timeout:g} s"))
        yield
    finally:
        os.close(fd)


def _import(modname: str, so: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(modname, so)
    mod = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(mod)
    except ImportError as exc:
        raise BuildError(f"cannot load the cached extension {so}: {exc}") from None
    return mod


def _build_extension(modname: str, so: Path, record: Path, srcs: list[tuple[str, bytes]],
                     hdrs: list[tuple[str, bytes]], cdef: str, glue: str,
                     flags: list[str], cc: str, libraries: Sequence[str]) -> None:
    """Build in a private folder of the cache from the bytes given; install the ``.so``,
    then its record (a run killed before the record leaves an entry that does not
    verify: the next run rebuilds it)."""
    with private_folder(so.parent, BUILD_PREFIX) as tmp:
        for name, data in srcs + hdrs:
            (tmp / name).write_bytes(data)
        objs = []
        for name, _ in srcs:
            failpoint("build.compile")
            obj = tmp / (Path(name).stem + ".o")
            _compile(cc, [*flags, "-c", name, "-o", obj.name], cwd=tmp)
            objs.append(str(obj))
        ffi = cffi.FFI()
        ffi.cdef(cdef)
        ffi.set_source(modname, glue, include_dirs=[str(tmp)], extra_objects=objs,
                       libraries=list(libraries))
        try:
            out = Path(ffi.compile(tmpdir=str(tmp), verbose=False))
        except Exception as exc:                # cffi.VerificationError, distutils errors
            if isinstance(exc, OSError):
                raise
            msg = " ".join(str(exc).split())[:300]
            raise BuildError(f"the cffi wrapper of {modname} does not build: {msg}") from None
        data = out.read_bytes()
        (tmp / "record.json").write_text(json.dumps(
            {"file": so.name, "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}))
        install_file(out, so)
        failpoint("build.record")
        install_file(tmp / "record.json", record)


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
