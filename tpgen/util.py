"""Shared helpers: the one way tpgen writes an output, so nothing is half-written.

Every output goes through this module:

* :func:`write_output` — one file (a CSV, a manifest annotation, a cache record): a
  unique temporary name in the same folder (``.NAME.<token>.tpgen-tmp``, ``flock``-ed
  by the writer until it is renamed), fsync, an atomic rename, fsync of the folder.
  Temporaries that a killed writer left (no process holds their lock) are removed by
  the next write into that folder. An existing symlink is written *through* (its
  target is replaced, the link kept); a pipe with a reader and a character device
  (``/dev/stdout``, ``/dev/null``, ``/dev/full``) are written through, never replaced;
  a folder, a FIFO that no process reads (it would block forever), a block device, a
  socket and a read-only file (as shell redirection refuses it) are refused.
  :func:`check_output` makes the checks that can be made before the work.
* :func:`publish_files` — several files of one folder that must change together (an
  emitted module): under an exclusive lock on the folder, every file is staged under a
  unique name and fsynced and the old files kept under a second name, then a journal
  naming them with their SHA-256 is written atomically, the renames are done, the new
  set checked and the journal removed. A run killed before the journal leaves the old
  files (its staged files are removed by the next run); a run killed after it is
  rolled forward by the next writer or reader (:func:`recover_folder`). A step that
  fails rolls the switch back: the journal is marked ``back`` first, so a rollback
  that is itself killed or fails is finished backwards by the next run, never
  forwards; the backups go only once the folder holds exactly one complete set.
* :func:`folder_lock` — the lock (``flock`` on the folder itself: no lock file is left).

Fault injection for the tests: ``TPGEN_FAILPOINTS="emit.rename#2=kill,write#1=enospc"``
makes the n-th passage through a named point (:func:`failpoint`) kill the process
(``kill``: SIGKILL, as ``kill -9``), send it SIGTERM or SIGINT (``term``, ``int``:
Python's handler runs at once, as if the signal came there), or raise the OSError of
that name (enospc, erofs, eio, eacces).
Unset, a failpoint costs one dictionary lookup.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import shutil
import signal
import stat
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterable, Iterator, Mapping

from .errors import OutputError

__all__ = ["write_output", "atomic_write_bytes", "atomic_write_text", "publish_files",
           "recover_folder", "interrupted", "folder_lock", "flock_wait", "failpoint", "JOURNAL", "STAGED_SUFFIX",
           "private_folder", "remove_abandoned", "scratch_folder", "install_file", "read_limited", "file_kind",
           "check_output", "check_folder", "output_folder"]

JOURNAL = ".tpgen-switch.json"      # the renames of a module switch in progress
STAGED_SUFFIX = ".tpgen-tmp"        # staged files: .<name>.<token>.tpgen-tmp
_BACK = b"\nback\n"                 # appended to a journal: the switch is rolled back
                                    # (its own line also after a journal without "\n")
LOCK_TIMEOUT_S = 120.0

_ERRNO = {"enospc": errno.ENOSPC, "erofs": errno.EROFS, "eio": errno.EIO,
          "eacces": errno.EACCES}
_SIGNALS = {"kill": signal.SIGKILL, "term": signal.SIGTERM, "int": signal.SIGINT}
_counts: dict[str, object] = {}


def failpoint(name: str) -> None:
    """Fault injection point ``name`` (see the module docstring); no-op unless
    ``TPGEN_FAILPOINTS`` names it."""
    spec = os.environ.get("TPGEN_FAILPOINTS")
    if not spec:
        _counts.clear()                      # the same spec set again counts from zero
        return
    if _counts.get("\0spec") != spec:       # a new spec counts from zero
        _counts.clear()
        _counts["\0spec"] = spec
    n = _counts[name] = _counts.get(name, 0) + 1
    for item in spec.split(","):
        where, _, action = item.strip().partition("=")
        point, _, nth = where.partition("#")
        if point != name or (nth and int(nth) != n):
            continue
        if action in _SIGNALS:               # raise_signal runs a Python handler at once
            signal.raise_signal(_SIGNALS[action])
            return                           # ignored (a second signal in the CLI)
        code = _ERRNO.get(action, errno.EIO)
        raise OSError(code, f"{os.strerror(code)} (injected at {name}#{n})")


# -- one file ---------------------------------------------------------------------------

def write_output(path: str | os.PathLike[str], data: bytes, *, key: str = "-o") -> None:
    """Write ``data`` to ``path`` so that it is either the old or the new content.

    A regular file is replaced by a rename (:func:`_replace_atomically`); the
    temporaries that killed writes left in its folder are removed first
    (:func:`_remove_abandoned_temporaries`).

    Raises
    ------
    OutputError
        ``path`` is refused (:func:`check_output`), is a FIFO that no process reads, or
        cannot be written (read-only, full, no permission): one line naming ``key``
        and the path.
    """
    p = Path(path)
    st = check_output(p, key=key)
    try:
        if st is not None and not stat.S_ISREG(st.st_mode):
            _write_through(p, data)        # a pipe, a terminal, /dev/null, /dev/full
        else:
            target = p.resolve() if p.is_symlink() else p
            _remove_abandoned_temporaries(target.parent)
            _replace_atomically(target, data)
    except OSError as exc:
        if exc.errno == errno.ENXIO and st is not None and stat.S_ISFIFO(st.st_mode):
            raise OutputError(key, f"{p} is a FIFO that no process reads (the write "
                              "would wait forever): start its reader first") from None
        raise OutputError(key, f"cannot write {p}: {exc.strerror or exc}") from None


def check_folder(path: str | os.PathLike[str], *, key: str = "-o") -> None:
    """Refuse an output folder (``emit -o``, ``firmware -o``, ``plot -o``) that is a
    file, before the work: the one wording of that refusal. A path that does not exist
    yet passes (it is created when written).

    Raises
    ------
    OutputError
        The path is empty or names an existing file: one line naming ``key``.
    """
    if str(path) == "":
        raise OutputError(key, "the output folder's path is empty")
    if os.path.lexists(path) and not os.path.isdir(path):
        raise _not_a_folder(path, key)


def _not_a_folder(path: str | os.PathLike[str], key: str) -> OutputError:
    return OutputError(key, f"{os.fsdecode(path)} is a file, not a folder: name a folder "
                       "(or remove the file)")


def output_folder(path: str | os.PathLike[str], *, key: str = "-o") -> Path:
    """``path`` as an existing folder, created with its parents (:func:`check_folder`
    first).

    Raises
    ------
    OutputError
        A file, or the folder cannot be created: one line naming ``key``.
    """
    check_folder(path, key=key)
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except FileExistsError:             # made a file since the check
        raise _not_a_folder(path, key) from None
    except OSError as exc:
        raise OutputError(key, f"cannot create {p}: {exc.strerror or exc}") from None
    return p


def check_output(path: str | os.PathLike[str], *, key: str = "-o") -> os.stat_result | None:
    """Refuse an output path that :func:`write_output` must not write, before the work.

    Refused: an empty path, a path ending with '/' (a folder's name, which ``Path``
    would drop), a path that cannot be looked up (too long, under a file, in
    a folder that cannot be entered), a folder, a block device, a socket, and an
    existing regular file that is read-only: one that this user may not write, or with
    no write permission bit at all (so root, whom the kernel lets write anything, is
    refused it too, as ``chmod a-w`` means). A symlink is judged by its target. A FIFO
    and a character device pass; whether a FIFO has a reader is known only when it is
    opened (:func:`write_output`).

    Returns
    -------
    os.stat_result or None
        The existing file's status (None: there is none yet).

    Raises
    ------
    OutputError
        One line naming ``key`` and the path.
    """
    p = Path(path)
    if str(path) == "":
        raise OutputError(key, "the output path is empty")
    if os.fsdecode(path).endswith(("/", os.sep)):   # Path() drops it: new.csv/ -> new.csv
        raise OutputError(key, f"{os.fsdecode(path)} ends with '/', which names a folder: "
                          "give a file name")
    try:
        st = os.stat(p)                    # follows symlinks: the target decides
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise OutputError(key, f"cannot write {p}: {exc.strerror}") from None
    mode = st.st_mode
    if stat.S_ISDIR(mode):
        raise OutputError(key, f"{p} is a folder, not a file")
    if stat.S_ISBLK(mode) or stat.S_ISSOCK(mode):
        raise OutputError(key, f"{p} is {file_kind(mode)}, not a file")
    if stat.S_ISREG(mode) and (not mode & 0o222 or not os.access(p, os.W_OK)):
        raise OutputError(key, f"{p} is read-only (mode {stat.S_IMODE(mode):04o}): "
                          "make it writable (chmod u+w) or name another file")
    return st


def _write_through(p: Path, data: bytes) -> None:
    # O_NONBLOCK: a FIFO without a reader fails at once (ENXIO) instead of waiting
    fd = os.open(p, os.O_WRONLY | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        os.set_blocking(fd, True)          # a reader is there: wait for it as a pipe does
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    finally:
        os.close(fd)


def _umask() -> int:
    """The process's umask, read without changing it where Linux tells it
    (/proc/self/status), else by setting and restoring it."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def _new_file_mode(p: Path) -> int:
    """The mode a replaced file keeps (its own), or a new file gets (0666 less the
    umask), as if it had been written in place: mkstemp's 0600 is only for the staging."""
    try:
        return stat.S_IMODE(os.stat(p).st_mode)
    except OSError:
        return 0o666 & ~_umask()


def _replace_atomically(p: Path, data: bytes) -> None:
    """Write ``data`` to a temporary beside ``p`` that this process holds ``flock``-ed
    until it is renamed to ``p`` (so a later run knows an abandoned one: it can lock
    it), fsync, rename, fsync of the folder."""
    fd, tmp = _locked_temporary(p)
    try:
        try:
            os.fchmod(fd, _new_file_mode(p))
            failpoint("write")
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
            failpoint("write.rename")
            os.replace(tmp, p)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
    finally:
        with contextlib.suppress(OSError):   # the data are fsynced: nothing is lost
            os.close(fd)                     # the lock goes after the rename, not before
    _fsync_dir(p.parent)


def _locked_temporary(p: Path) -> tuple[int, str]:
    """A new temporary ``.NAME.<token>.tpgen-tmp`` beside ``p``, open and ``flock``-ed."""
    while True:
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=STAGED_SUFFIX)
        fcntl.flock(fd, fcntl.LOCK_EX)       # a cleaner that locked it first removes it
        if os.fstat(fd).st_nlink > 0:
            return fd, tmp
        os.close(fd)                         # removed meanwhile: take another


def _remove_abandoned_temporaries(d: Path) -> None:
    """Remove the temporaries ``.NAME.<token>.tpgen-tmp`` in folder ``d`` that no
    process holds (left by a killed write). Not while a module switch holds the
    folder's lock, nor when a switch's journal is there (its staged files and backups
    are :func:`recover_folder`'s); never waits."""
    try:
        fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        if not (d / JOURNAL).exists():
            for p in d.glob(f".*{STAGED_SUFFIX}"):
                _remove_if_unlocked(p)
    except OSError:
        pass                                 # locked by a switch, or cannot be listed
    finally:
        os.close(fd)


def _remove_if_unlocked(p: Path) -> bool:
    """Remove the regular file ``p`` if its ``flock`` can be taken (no writer holds
    it) and the name is still that file; returns whether it was removed."""
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_NOCTTY)
    except OSError:
        return False
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            return False
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        now = os.lstat(p)
        if (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino):
            return False
        os.unlink(p)
        return True
    except OSError:
        return False                         # held by a writer, or gone meanwhile
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, *, key: str = "-o") -> None:
    """:func:`write_output` (kept for the callers' readability)."""
    write_output(path, data, key=key)


def atomic_write_text(path: str | os.PathLike[str], text: str, *, key: str = "-o") -> None:
    write_output(path, text.encode("utf-8"), key=key)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# -- a folder of files that change together ----------------------------------------------

@contextlib.contextmanager
def folder_lock(d: str | os.PathLike[str], *, shared: bool = False,
                timeout: float = LOCK_TIMEOUT_S, key: str = "-o") -> Iterator[None]:
    """Hold ``flock`` on the folder ``d`` (exclusive, or shared for readers).

    Raises
    ------
    OutputError
        The folder cannot be opened, or another tpgen holds it longer than ``timeout``.
    """
    try:
        fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
    except OSError as exc:
        raise OutputError(key, f"cannot open {d}: {exc.strerror}") from None
    try:
        flock_wait(fd, shared=shared, timeout=timeout,
                   timed_out=lambda: OutputError(key, f"{d} is locked by another tpgen run "
                                                 f"for more than {timeout:g} s"))
        yield
    finally:
        os.close(fd)                         # releases the lock


def flock_wait(fd: int, *, shared: bool = False, timeout: float = LOCK_TIMEOUT_S,
               timed_out: Callable[[], Exception]) -> None:
    """Take ``flock`` on ``fd`` (shared or exclusive), polling every 20 ms; raise
    ``timed_out()`` after ``timeout`` seconds."""
    mode = (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB
    deadline = time.monotonic() + timeout
    while True:
        try:
            fcntl.flock(fd, mode)
            return
        except BlockingIOError:
            if time.monotonic() > deadline:
                raise timed_out() from None
            time.sleep(0.02)


def publish_files(out: str | os.PathLike[str], blobs: Mapping[str, bytes], *,
                  remove: Callable[[Path], Iterable[str]] | None = None,
                  check: Callable[[Path], None] | None = None, key: str = "-o") -> None:
    """Replace the files ``blobs`` (name → bytes) of folder ``out`` all together, and
    delete the files ``remove(out)`` names (evaluated under the lock), in one switch.

    ``check(out)`` runs under the lock after recovery and before anything is written
    (the caller's ownership checks); it raises to refuse. Files are switched in the
    order given (put the one that makes the set valid, the manifest, last).

    Raises
    ------
    OutputError
        The folder cannot be created, locked or written, or a step of the switch fails.
        The message says what the folder holds: "the module is as it was" only when the
        rollback is done and every old file is checked back (SHA-256); else the folder
        is between the old and the new module, its journal and backups are kept, and
        the message says what the next tpgen run on it does (restore the old module,
        or complete the switch).

    Notes
    -----
    The journal (:data:`JOURNAL`) is one JSON line naming, with their SHA-256, the
    staged new files, the backups of the old ones (second hard links) and the files to
    delete. A rollback appends the line ``back`` (fsynced) *before* its first restoring
    step: a journal with it is rolled back by every later run, one without it rolled
    forward. The append needs no rename and no new name (and, in a journal's last
    block, no new space), so a failing rename does not stop it; if it is torn, no
    restoring step has run yet, and either direction then ends with a complete module. Every step in either direction
    is idempotent (see :func:`_roll_forward`, :func:`_restore`), and nothing the
    journal names is deleted before the folder is checked to hold exactly the old or
    exactly the new set and the journal is gone.
    """
    d = Path(out)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(key, f"cannot create {d}: {exc.strerror}") from None
    with folder_lock(d, key=key):
        recover_folder(d, key=key)
        if check is not None:
            check(d)
        plan: dict = {"format": 2, "renames": [], "backups": [], "removes": []}
        try:
            _stage(d, blobs, remove, plan, key)
            _replace_atomically(d / JOURNAL, json.dumps(plan).encode() + b"\n")
        except BaseException as exc:
            if not (d / JOURNAL).exists():     # not committed: drop what was staged
                for tmp in _journal_files(plan):
                    with contextlib.suppress(OSError):
                        (d / tmp).unlink()
            if isinstance(exc, OSError):
                raise OutputError(key, f"cannot write {d}: {exc.strerror or exc}") from None
            raise
        _switch(d, plan, key)


def _stage(d: Path, blobs: Mapping[str, bytes], remove: Callable | None, plan: dict,
           key: str) -> None:
    """Write every new file under a staged name (fsynced), and keep every old file it
    replaces or that ``remove`` names under a backup name; record both, with their
    SHA-256, in ``plan`` (before each file is made, so a failure removes it)."""
    token = os.urandom(6).hex()
    for name, data in blobs.items():
        if (d / name).is_dir():
            raise OutputError(key, f"{d / name} is a folder, not a file")
        tmp = f".{name}.{token}{STAGED_SUFFIX}"
        plan["renames"].append([tmp, name, hashlib.sha256(data).hexdigest()])
        with open(d / tmp, "xb") as fh:
            failpoint("emit.write")
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    gone = [n for n in (remove(d) if remove else ()) if n not in blobs]
    for name in list(blobs) + gone:
        if (d / name).is_file():             # the old file, to roll back to
            entry = [f".{name}.{token}.old{STAGED_SUFFIX}", name, None]
            plan["backups"].append(entry)
            _keep_copy(d / name, d / entry[0])
            entry[2] = _sha(d / entry[0])
            if name in gone:
                plan["removes"].append(name)


def _keep_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)                      # a second name: no copy, same bytes
    except OSError:
        shutil.copy2(src, dst)                 # no hard links here (or an immutable file)


def _sha(p: Path) -> str | None:
    """The SHA-256 of file ``p`` (None: it cannot be read, or is not there)."""
    try:
        return hashlib.sha256(p.read_bytes()).hexdigest()
    except OSError:
        return None


class _StepFailed(Exception):
    """A step of a module switch failed; ``what`` says which and why, in one line."""

    def __init__(self, action: str, exc: OSError | str) -> None:
        reason = exc if isinstance(exc, str) else (exc.strerror or str(exc))
        self.what = f"{action}: {reason}"
        super().__init__(self.what)


def _switch(d: Path, plan: dict, key: str) -> None:
    """Do the renames of the journal just written, check the new set, drop the
    journal; if a step fails, roll back (:func:`_roll_back`)."""
    try:
        _roll_forward(d, plan)
        if not _holds(d, plan, new=True):
            raise _StepFailed(f"cannot switch {d}", "a new file is not in place")
    except _StepFailed as exc:
        _roll_back(d, plan, key, exc.what)
        raise OutputError(key, f"{exc.what}; the module is as it was") from None
    try:
        _drop_journal(d, plan)
    except OSError as exc:                   # the switch is done; only its journal is left
        raise OutputError(key, f"cannot remove the journal {d / JOURNAL}: "
                          f"{exc.strerror or exc}; the new files are in place, and the "
                          "next tpgen run on the folder finishes the switch") from None


def _roll_forward(d: Path, plan: dict) -> None:
    """Do the journal's renames (a staged file that is gone was renamed already) and
    deletions, then fsync the folder: rerun after a kill, it continues where it was.
    Raises :class:`_StepFailed`."""
    for tmp, name, _ in plan["renames"]:
        try:
            failpoint("emit.rename")
            if (d / tmp).exists():
                os.replace(d / tmp, d / name)
        except OSError as exc:
            raise _StepFailed(f"cannot write {d / name}", exc) from None
    for name in plan["removes"]:
        try:
            failpoint("emit.remove")
            (d / name).unlink(missing_ok=True)
        except OSError as exc:
            raise _StepFailed(f"cannot remove {d / name}", exc) from None
    _fsync_dir(d)


def _roll_back(d: Path, plan: dict, key: str, cause: str, *,
               recorded: bool = False) -> None:
    """Put the old module back after ``cause`` (a failed step, one line), checked.

    First the journal is marked ``back`` (unless ``recorded``), then every old file is
    restored (:func:`_restore`), the folder checked to hold exactly the old set, and
    the journal, the staged files and the backups removed, in that order.

    Raises
    ------
    OutputError
        A step fails: the journal and the backups are kept, and the message says that
        the folder is between the old and the new module and what the next tpgen run
        on it does; or only the journal cannot be removed (the old module is back).
    """
    if not recorded:
        try:
            _record_back(d)
        except OSError as exc:
            raise OutputError(key, f"{cause}; the rollback cannot be recorded "
                              f"({exc.strerror or exc}): {_between(d)}") from None
    try:
        _restore(d, plan)
        if not _holds(d, plan, new=False):
            raise _StepFailed(f"cannot roll back {d}", "an old file is not back")
    except _StepFailed as exc:
        raise OutputError(key, f"{cause}; putting the old module back failed "
                          f"({exc.what}): {_between(d)}") from None
    try:
        _drop_journal(d, plan)
    except OSError as exc:
        raise OutputError(key, f"{cause}; the module is as it was, but its journal "
                          f"{d / JOURNAL} cannot be removed ({exc.strerror or exc}): the "
                          "next tpgen run on the folder removes it") from None


def _record_back(d: Path) -> None:
    """Append the line ``back`` to the journal and fsync it: from now on every run
    rolls this switch back (see :func:`publish_files`, Notes)."""
    failpoint("emit.back")
    fd = os.open(d / JOURNAL, os.O_WRONLY | os.O_APPEND)
    try:
        os.write(fd, _BACK)
        os.fsync(fd)
    finally:
        os.close(fd)


def _restore(d: Path, plan: dict) -> None:
    """Put every old file back and remove the files the switch created.

    An old file comes back as a new link of its backup renamed over the name, so the
    backup itself stays until the folder is checked; a file that holds its old bytes
    already is left alone, and a created file that is gone is done: rerun after a kill
    at any step, it continues where it was. Raises :class:`_StepFailed`.
    """
    olds = {name for _, name, _ in plan["backups"]}
    for bak, name, sha in plan["backups"]:
        if sha is not None and _sha(d / name) == sha:
            continue
        again = d / _restore_name(bak)
        try:
            if os.path.lexists(again):       # left by a run killed here
                again.unlink()
            _keep_copy(d / bak, again)
            failpoint("emit.restore")
            os.replace(again, d / name)
        except OSError as exc:
            raise _StepFailed(f"cannot put back {d / name}", exc) from None
    for _, name, _ in plan["renames"]:
        if name not in olds and os.path.lexists(d / name):
            try:
                failpoint("emit.restore")
                (d / name).unlink()
            except OSError as exc:
                raise _StepFailed(f"cannot remove {d / name}", exc) from None
    _fsync_dir(d)


def _holds(d: Path, plan: dict, *, new: bool) -> bool:
    """Whether folder ``d`` holds exactly the new set (every switched file with its new
    SHA-256, every deleted one gone) or, ``new`` false, exactly the old set (every
    backed-up file with its old SHA-256, every created one gone)."""
    if new:
        have = [(name, sha) for _, name, sha in plan["renames"]]
        absent = list(plan["removes"])
    else:
        have = [(name, sha) for _, name, sha in plan["backups"]]
        olds = {name for name, _ in have}
        absent = [name for _, name, _ in plan["renames"] if name not in olds]
    return (all(_sha(d / n) == sha if sha else (d / n).is_file() for n, sha in have)
            and not any(os.path.lexists(d / n) for n in absent))


def _drop_journal(d: Path, plan: dict) -> None:
    """Remove the journal of a folder checked complete, then what it names (staged
    files, backups, restore links). Raises OSError if the journal stays: then all stay."""
    failpoint("emit.journal")
    (d / JOURNAL).unlink(missing_ok=True)
    _fsync_dir(d)
    for name in _journal_files(plan):
        with contextlib.suppress(OSError):
            (d / name).unlink(missing_ok=True)


def _journal_files(plan: dict) -> list[str]:
    """The staged files, backups and restore links of a switch."""
    baks = [bak for bak, _, _ in plan["backups"]]
    return [tmp for tmp, _, _ in plan["renames"]] + baks + [_restore_name(b) for b in baks]


def _restore_name(bak: str) -> str:
    """The name under which backup ``bak`` is linked again to be renamed back."""
    return bak.removesuffix(".old" + STAGED_SUFFIX) + ".back" + STAGED_SUFFIX


def _between(d: Path) -> str:
    """The state of a switch that cannot go on now, and what the next run does (read
    from the journal on disk, so that it is what the next run will do)."""
    try:
        back = _read_journal(d)[1]
        then = ("restores the old module" if back else
                "completes the switch to the new module")
    except (OSError, ValueError):
        then = "puts one complete module back"
    return (f"the folder is between the old and the new module (its journal and "
            f"backups are kept), and the next tpgen run on it {then}")


def _read_journal(d: Path) -> tuple[dict, bool]:
    """The plan in the journal of folder ``d``, and whether it is rolled back (the
    ``back`` line). A journal of an older tpgen (no SHA-256) reads with ``None`` for
    them. Raises OSError, or ValueError for what is not a journal tpgen wrote."""
    head, _, tail = (d / JOURNAL).read_bytes().partition(b"\n")
    try:
        raw = json.loads(head)
        plan = {part: [_journal_entry(e) for e in raw[part]]
                for part in ("renames", "backups")}
        plan["removes"] = [_plain_name(n) for n in raw["removes"]]
    except (KeyError, TypeError) as exc:
        raise ValueError(f"not a switch journal: {exc}") from None
    return plan, bool(tail)


def _journal_entry(e: list) -> list:
    tmp, name, *sha = e
    if len(sha) > 1 or not all(s is None or isinstance(s, str) for s in sha):
        raise ValueError(f"not a switch journal entry: {e!r}")
    return [_plain_name(tmp), _plain_name(name), sha[0] if sha else None]


def _plain_name(n: object) -> str:
    if not isinstance(n, str) or n in ("", ".", "..") or "/" in n or "\0" in n:
        raise ValueError(f"not a file name of the folder: {n!r}")
    return n


def recover_folder(d: str | os.PathLike[str], *, key: str = "-o") -> bool:
    """Finish a switch a killed or failed run left, in its journal's direction, and
    remove staged leftovers that no process holds. Call under the folder's exclusive
    lock. Returns whether anything was done.

    Forward, a rename that fails leaves the journal for the next run (the new files
    are all staged); a forward switch that cannot end complete (a staged file is gone)
    is rolled back. Back, the old module is restored (:func:`_roll_back`).

    Raises
    ------
    OutputError
        The switch cannot be finished now: the message says what the next run does.
    """
    d = Path(d)
    done = False
    if (d / JOURNAL).exists():
        try:
            plan, back = _read_journal(d)
        except OSError as exc:               # kept, and what it names: it may be read later
            raise OutputError(key, f"cannot read the journal {d / JOURNAL}: "
                              f"{exc.strerror or exc}; {_between(d)}") from None
        except ValueError:
            # not a journal tpgen wrote (it is renamed into place complete): drop it
            (d / JOURNAL).unlink(missing_ok=True)
        else:
            _resume(d, plan, back, key)
        done = True
    for p in d.glob(f".*{STAGED_SUFFIX}"):
        done = _remove_if_unlocked(p) or done
    return done


def _resume(d: Path, plan: dict, back: bool, key: str) -> None:
    """Finish the switch of the journal ``plan`` in its direction (see
    :func:`recover_folder`)."""
    cause = f"cannot finish the interrupted switch of {d}"
    if not back:
        try:
            _roll_forward(d, plan)
        except _StepFailed as exc:
            raise OutputError(key, f"{cause}: {exc.what}; {_between(d)}") from None
        if _holds(d, plan, new=True):
            try:
                _drop_journal(d, plan)
            except OSError as exc:
                raise OutputError(key, f"cannot remove the journal {d / JOURNAL}: "
                                  f"{exc.strerror or exc}; the new files are in place, "
                                  "and the next tpgen run on the folder removes "
                                  "it") from None
            return
        cause += " (a staged file is gone)"
    _roll_back(d, plan, key, cause, recorded=back)


def interrupted(d: str | os.PathLike[str]) -> bool:
    """Whether a switch into folder ``d`` was interrupted (its journal is there)."""
    return (Path(d) / JOURNAL).exists()


# -- private work folders (build caches) ----------------------------------------------------

@contextlib.contextmanager
def private_folder(parent: str | os.PathLike[str], prefix: str) -> Iterator[Path]:
    """A new folder ``parent/<prefix><random>``, ``flock``-ed by this process while the
    block runs and removed after it. A process killed inside the block leaves the
    folder, unlocked: :func:`remove_abandoned` removes it on a later run."""
    while True:
        p = Path(tempfile.mkdtemp(dir=parent, prefix=prefix))
        try:
            fd = os.open(p, os.O_RDONLY | os.O_DIRECTORY)
        except FileNotFoundError:            # a cleaner took it before the lock
            continue
        fcntl.flock(fd, fcntl.LOCK_EX)       # a cleaner that got it first removes it
        if os.fstat(fd).st_nlink > 0:
            break
        os.close(fd)                         # removed meanwhile: take another
    try:
        yield p
    finally:
        shutil.rmtree(p, ignore_errors=True)
        os.close(fd)


def scratch_folder(prefix: str) -> contextlib.AbstractContextManager[Path]:
    """A private work folder ``<tmp>/<prefix><random>`` in the system's temporary folder
    (:func:`private_folder`), after removing the ones killed runs left
    (:func:`remove_abandoned`): a ``kill -9`` leaves one folder until the next run."""
    remove_abandoned(tempfile.gettempdir(), prefix)
    return private_folder(tempfile.gettempdir(), prefix)


def remove_abandoned(parent: str | os.PathLike[str], prefix: str) -> list[Path]:
    """Remove the folders ``parent/<prefix>*`` of :func:`private_folder` whose process
    is gone (their ``flock`` can be taken); returns them. Never waits."""
    removed = []
    for p in sorted(Path(parent).glob(f"{prefix}*")):
        try:
            fd = os.open(p, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)                     # in use
            continue
        try:
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
        finally:
            os.close(fd)
    return removed


def install_file(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Move the finished file ``src`` to ``dst`` (same file system) so that ``dst`` is
    the old or the complete new file: fsync of the file, rename, fsync of the folder.
    Raises OSError."""
    with open(src, "rb") as fh:
        os.fsync(fh.fileno())
    failpoint("install")
    os.replace(src, dst)
    _fsync_dir(Path(dst).parent)


# -- reading an input file -----------------------------------------------------------

def file_kind(mode: int) -> str:
    """What a file that is not a regular file is: "a folder", "a FIFO", ..."""
    for test, kind in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return kind
    return "not a file"


def read_limited(path: str, limit: int, error: Callable[[str], Exception], *,
                 noun: str, expected: str, missing: str = "") -> bytes:
    """The bytes of an input file the user named (a config, a measurement file).

    Opened without blocking (a FIFO without a writer does not hang) and without becoming
    a controlling terminal; only a regular file; at most ``limit`` bytes, also when it
    grows while it is read. Every refusal is ``error(message)``: ``no such file`` +
    ``missing``, ``not a regular file (a folder): `` + ``expected``, ``N bytes: larger
    than `` + ``noun`` + `` may be (limit bytes)``, ``cannot read: ...``.
    """
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise error("no such file" + missing) from None
    except OSError as exc:
        raise error(f"cannot read: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"not a regular file ({file_kind(st.st_mode)}): {expected}")
        if st.st_size > limit:
            raise error(f"{st.st_size} bytes: larger than {noun} may be ({limit} bytes)")
        chunks, size = [], 0
        while size <= limit:                 # the file may grow while it is read
            chunk = os.read(fd, limit + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > limit:
            raise error(f"larger than {noun} may be ({limit} bytes)")
    except OSError as exc:
        raise error(f"cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    return b"".join(chunks)
