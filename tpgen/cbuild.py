"""Shared helpers (below every stage): compile C with the system compiler into a cffi
extension, cached.

The build cache (:func:`cache_dir`; ``$TPGEN_CACHE_DIR``) holds each extension under a
name hashed from everything that goes into it (the source bytes, flags, compiler,
Python, cffi), beside a record of its size and SHA-256 (``<name>.json``):

* every source is read once; the bytes hashed for the name are the bytes compiled
  (written into the private build folder);
* an entry is verified (size, SHA-256) before it is imported — a truncated or foreign
  ``.so`` is never loaded — and a missing, damaged or unverifiable one is rebuilt;
* a build holds the entry's lock (``<name>.lock``) and runs in a private folder
  ``.build-*`` held by an ``flock`` (:func:`tpgen.util.private_folder`); the ``.so``
  and then its record are renamed into place; the folders of killed builds are
  removed by the next build (:func:`tpgen.util.remove_abandoned`);
* a cache that cannot be used (not a folder, read-only, full) is one
  :class:`~tpgen.errors.OutputError` naming it and ``TPGEN_CACHE_DIR``;
* the compiler runs through :func:`run_tool` (so do make and the simulators of the
  target stage): neither it nor what it starts outlives this process, even one killed
  by SIGKILL. The cffi wrapper is compiled and linked the same way, with Python's own
  compiler and flags (``sysconfig``), not through setuptools.

The verify stage builds the generated modules with it (:mod:`tpgen.verify.build`), the
simulate stage its compiled sampled loop (:mod:`tpgen.control.sampled`).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import hashlib
import importlib.util
import json
import os
import shlex
import shutil
import signal
import stat
import subprocess
import sys
import sysconfig
from pathlib import Path
from types import ModuleType
from typing import Callable, Iterator, Sequence, Union

import cffi
from cffi.recompiler import make_c_source

from .errors import BuildError, OutputError
from .util import (LOCK_TIMEOUT_S, failpoint, flock_wait, install_file, private_folder,
                   remove_abandoned)

__all__ = ["CFLAGS", "CACHE_KEY", "BUILD_PREFIX", "Source", "cache_dir", "cache_errors",
           "compile_c", "load_extension", "run_tool", "die_with_parent"]

CACHE_KEY = "TPGEN_CACHE_DIR"       # what a cache error names
BUILD_PREFIX = ".build-"            # private build folders in the cache
#: a source: a path (read once here) or ``(file name, bytes)`` already read
Source = Union[str, "os.PathLike[str]", tuple[str, bytes]]

CFLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Wconversion", "-Wpedantic", "-Werror")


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


# -- running a tool that must not outlive this process -----------------------------------

if sys.platform.startswith("linux"):
    try:
        _PRCTL = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # pragma: no cover
        _PRCTL = None
else:  # pragma: no cover
    _PRCTL = None
_PR_SET_PDEATHSIG = 1
# the guard: a shell that starts the tool in the background and, on SIGTERM (sent by the
# kernel when this process dies), kills its whole process group, the tool's children too
_GUARD = 'trap "kill -s KILL 0" TERM; "$@" & wait $!'


def _executable(name: str, cwd: str | os.PathLike[str] | None) -> str:
    """The tool's path as :class:`subprocess.Popen` would find it (OSError if none)."""
    if os.sep in name:
        path = os.path.join(os.fspath(cwd or "."), name)
        if not os.path.isfile(path):
            raise FileNotFoundError(errno.ENOENT, "No such file or directory", name)
        if not os.access(path, os.X_OK):
            raise PermissionError(errno.EACCES, "Permission denied", name)
        return os.path.abspath(path)
    found = shutil.which(name)
    if found is None:
        raise FileNotFoundError(errno.ENOENT, "No such file or directory", name)
    return found


def die_with_parent(parent: int, sig: int) -> Callable[[], None] | None:
    """A ``preexec_fn`` that makes the child get ``sig`` when process ``parent`` (this
    one, ``os.getpid()`` before the fork) dies, even by SIGKILL
    (``prctl(PR_SET_PDEATHSIG)``), and exits at once if it is already gone; None where
    the call does not exist (not Linux)."""
    if _PRCTL is None:
        return None

    def preexec() -> None:                      # in the child, before its exec
        _PRCTL(_PR_SET_PDEATHSIG, int(sig))
        if os.getppid() != parent:              # the parent died before the prctl
            os._exit(1)
    return preexec


def run_tool(cmd: Sequence[str], *, cwd: str | os.PathLike[str] | None = None,
             timeout: float | None = None,
             errors: str | None = None) -> subprocess.CompletedProcess:
    """Run a tool (a compiler, make, a simulator) with its output captured as text, so
    that neither it nor any process it starts outlives this process.

    The tool runs in a session (process group) of its own, without stdin. When this
    call ends by an exception (Ctrl-C, the CLI's SIGTERM, ``timeout``) the group is
    killed (SIGKILL) and reaped. On Linux the tool is started by a shell guard
    (:data:`_GUARD`) that gets SIGTERM when this thread's process dies, even by SIGKILL
    (``PR_SET_PDEATHSIG``), and then kills the group: ``kill -9`` of tpgen leaves no
    gcc, cc1, make or simavr behind.

    Returns
    -------
    subprocess.CompletedProcess
        As :func:`subprocess.run` (a tool killed by signal N: status 128 + N).

    Raises
    ------
    OSError
        The tool is not found or cannot run.
    subprocess.TimeoutExpired
        After ``timeout`` s (the group is killed first).
    """
    argv = [_executable(os.fspath(cmd[0]), cwd), *map(os.fspath, cmd[1:])]
    preexec = None
    if _PRCTL is not None:
        argv = ["/bin/sh", "-c", _GUARD, "tpgen-guard", *argv]
        preexec = die_with_parent(os.getpid(), signal.SIGTERM)
    proc = subprocess.Popen(argv, cwd=cwd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, errors=errors,
                            start_new_session=True, preexec_fn=preexec)
    try:
        out, err = proc.communicate(timeout=timeout)
    except BaseException:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def _cc_version(cc: str) -> str:
    try:
        r = run_tool([cc, "--version"])
        if r.returncode != 0:
            raise OSError(r.returncode, "failed")
        return r.stdout.splitlines()[0]
    except (OSError, IndexError):
        raise BuildError(f"C compiler {cc!r} not found") from None


def compile_c(cc: str, args: Sequence[str],
              cwd: str | os.PathLike[str] | None = None) -> subprocess.CompletedProcess:
    """Run the C compiler ``cc`` with ``args`` (:func:`run_tool`); a compiler that is
    missing or fails is a BuildError with its first error line."""
    try:
        r = run_tool([cc, *args], cwd=cwd)
    except OSError as exc:
        raise BuildError(f"C compiler {cc!r} cannot run: {exc.strerror or exc}") from None
    if r.returncode != 0:
        lines = [ln for ln in (r.stderr or r.stdout).splitlines() if "error" in ln]
        raise BuildError((lines[0] if lines else r.stderr.strip()[:500]) or "compile failed")
    return r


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
            compile_c(cc, [*flags, "-c", name, "-o", obj.name], cwd=tmp)
            objs.append(str(obj))
        out = _build_wrapper(modname, so.name, tmp, glue, cdef, objs, libraries)
        data = out.read_bytes()
        (tmp / "record.json").write_text(json.dumps(
            {"file": so.name, "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}))
        install_file(out, so)
        failpoint("build.record")
        install_file(tmp / "record.json", record)


def _build_wrapper(modname: str, so_name: str, tmp: Path, glue: str, cdef: str,
                   objs: list[str], libraries: Sequence[str]) -> Path:
    """The cffi wrapper ``tmp/so_name``: its C source (cffi's ``make_c_source``, as
    :meth:`cffi.FFI.emit_c_code` writes it, without printing) compiled and linked with
    ``objs`` by Python's own compiler, flags and linker (``sysconfig``: CC, CFLAGS,
    CCSHARED, LDSHARED), through :func:`run_tool`."""
    ffi = cffi.FFI()
    ffi.cdef(cdef)
    make_c_source(ffi, modname, glue, str(tmp / f"{modname}.c"), verbose=False)
    var = sysconfig.get_config_var
    paths = sysconfig.get_paths()
    includes = sorted({paths["include"], paths["platinclude"]})
    compile_ = [*shlex.split(var("CC") or "cc"), *shlex.split(var("CFLAGS") or ""),
                *shlex.split(var("CCSHARED") or ""), *(f"-I{d}" for d in includes),
                f"-I{tmp}", "-c", f"{modname}.c", "-o", f"{modname}.o"]
    link = [*shlex.split(var("LDSHARED") or "cc -shared"), f"{modname}.o", *objs,
            "-o", so_name, *(f"-l{lib}" for lib in libraries)]
    for cmd in (compile_, link):
        try:
            r = run_tool(cmd, cwd=tmp)
        except OSError as exc:
            r = subprocess.CompletedProcess(cmd, 127, "", f"{cmd[0]}: {exc.strerror or exc}")
        if r.returncode != 0:
            msg = " ".join((r.stderr or r.stdout).split())[:300] or f"status {r.returncode}"
            raise BuildError(f"the cffi wrapper of {modname} does not build: {msg}")
    return tmp / so_name
