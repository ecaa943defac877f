"""Friction/servo model stage: identify friction (and inertia) from measurements.

Two experiments, each read from a CSV file (:func:`read_steady_state`,
:func:`read_transient`) and fitted by robust nonlinear least squares
(:func:`fit_friction`, :func:`fit_transient`):

* **steady state** — constant-velocity runs, one row per run: the velocity ω [rad/s]
  and the torque that holds it, measured as ``torque`` [N·m] or as ``current`` [A]
  times the config's Kt. At a constant velocity J dω/dt = 0, so the motor torque
  equals the friction torque τ_f(ω) of :data:`~tpgen.model.friction.FRICTION_MODELS`;
  both directions are fitted together (τ_f is odd in ω).
* **transient** — an open-loop voltage run (the paper's Fig. 7): time [s], voltage
  [V], velocity [rad/s], current [A]. The mechanical equation
  J dω/dt = Kt i − τ_f(ω) is integrated over short windows of the motion, which gives
  J and the Coulomb and viscous friction (the Stribeck part is kept from the config).

Reading and validating a file is separate from fitting: the fits are plain functions
over numpy arrays. Every problem with the data raises :class:`DataError` (an
:class:`~tpgen.errors.InputError`: one line, exit status 2 in the CLI) naming the file,
and where it helps the line and column.
"""

from __future__ import annotations

import codecs
import csv
import io
import math
import os
import re
from array import array
from dataclasses import dataclass, field, replace
from typing import Callable, Iterator

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import least_squares

from ..errors import InputError
from ..util import read_limited
from .config import LIMITS
from .friction import FRICTION_MODELS, Friction, folded_law, friction_torque, magnitude_function

__all__ = ["IDENTIFY_MODELS", "MIN_EXTRA_POINTS", "MIN_PER_DIRECTION", "MAX_DATA_BYTES",
           "MAX_RUNS", "RUNS_Z_LIMIT", "RESIDUAL_LIMIT", "fit_refusal", "refusal_message",
           "best_model", "TRANSIENT_WINDOW", "DataError", "SteadyStateData", "TransientData", "FitResult",
           "read_steady_state", "read_transient", "min_points", "fit_friction",
           "fit_transient", "friction_toml", "motor_toml"]

#: The friction models ``tpgen identify`` fits from steady-state runs.
IDENTIFY_MODELS: tuple[str, ...] = ("stribeck-lorentz", "stribeck-exp", "coulomb-viscous")
#: A fit needs at least (parameters + MIN_EXTRA_POINTS) rows: that many degrees of freedom
#: are left for the residual variance the standard errors are scaled by.
MIN_EXTRA_POINTS = 6
#: Runs needed in each direction of motion.
MIN_PER_DIRECTION = 2
MAX_DATA_BYTES = 64 << 20          # a measurement file is at most 64 MiB
#: A steady-state file has one row per constant-velocity run: more rows than this are
#: samples, not runs (the fit takes about 1 s per 100 000 rows).
MAX_RUNS = 100_000
_LINES_CHUNK = 1 << 20             # characters the exact reader splits into lines at once
_CHECK_CHUNK = 1 << 23             # bytes the vectorised reader checks at once
# bytes that send a data row to the exact reader: control characters (but tab, CR, LF),
# a quote, '#' (a comment or not a number), DEL and every non-ASCII byte
_SLOW_BYTES = np.ones(256, dtype=bool)
_SLOW_BYTES[[9, 10, 13]] = False
_SLOW_BYTES[32:127] = False
_SLOW_BYTES[[34, 35]] = True
TRANSIENT_WINDOW = 0.02            # s: the integration window of the transient fit
_MAX_NFEV = 2000                   # function evaluations per least_squares start
#: A fit is refused (:func:`fit_refusal`) when its residual RMS exceeds this share of
#: the RMS measured torque (steady state) or drive torque (transient).
RESIDUAL_LIMIT = 0.5
_RANGE_TOL = 1e-3                  # within 0.1 % of a range limit counts as on it
_RANGE_KEYS = {"Fc": "friction.Fc", "Fs": "friction.Fs", "Fv": "friction.Fv",
               "ws": "friction.ws", "delta": "friction.delta", "J": "motor.J"}

# units a column header may carry in brackets, e.g. "velocity [rad/s]"
_UNITS = {"velocity": ("rad/s",), "torque": ("n m", "nm", "n*m", "n·m", "n.m"),
          "current": ("a",), "time": ("s",), "voltage": ("v",)}
# the largest magnitude a measured value may have (the config's own limits: a velocity
# within tp.domain's 1e6 rad/s, a torque within friction's 1e6 N m): larger is a broken
# file, and 1e308 would overflow the fit's squares
_MAX_ABS = {"velocity": LIMITS["tp.domain"][1], "torque": LIMITS["friction.Fs"][1],
            "current": 1e6, "voltage": 1e6, "time": 1e10}
_UNIT_TEXT = {"velocity": "rad/s", "torque": "N m", "current": "A", "time": "s",
              "voltage": "V"}
# the unit of each friction parameter, for reports and the TOML comments
_PARAM_UNITS = {"Fc": "N m", "Fs": "N m", "Fv": "N m s/rad", "ws": "rad/s", "delta": "",
                "J": "kg m^2"}
_HINTS = {"Fc": "runs over a wider speed range", "Fs": "runs at low speed (below ws)",
          "Fv": "runs at high speed", "ws": "runs at low speed, around and below ws",
          "delta": "runs over a wider speed range", "J": "a run with more acceleration "
          "(a larger or faster voltage swing)"}


class DataError(InputError):
    """A measurement file is missing, unreadable, not a CSV table, or its values cannot
    be fitted (too few, one direction only, not finite, ...). ``key`` is the file."""


# -- reading ---------------------------------------------------------------------------

@dataclass(frozen=True)
class SteadyStateData:
    """Constant-velocity runs, one per row.

    Attributes
    ----------
    velocity : ndarray (n,)
        ω of each run [rad/s], nonzero.
    torque : ndarray (n,)
        The motor torque that holds it [N·m] (``current`` × Kt when the file gives
        current), positive when it drives towards positive velocity.
    source : str
        ``"torque"`` or ``"current"``: the column the torque came from.
    Kt : float or None
        The torque constant used for ``current`` [N·m/A].
    path : str
        The file.
    lines : ndarray (n,) of int
        Each row's line number in the file (for messages).
    """

    velocity: np.ndarray
    torque: np.ndarray
    source: str
    Kt: float | None
    path: str
    lines: np.ndarray


@dataclass(frozen=True)
class TransientData:
    """A recorded open-loop run: time [s], voltage [V], velocity [rad/s], current [A]."""

    time: np.ndarray
    voltage: np.ndarray
    velocity: np.ndarray
    current: np.ndarray
    path: str


def _read_text(path: str) -> tuple[bytes, str]:
    """The file's bytes and text: a regular file of at most MAX_DATA_BYTES
    (:func:`tpgen.util.read_limited`), UTF-8 without NUL bytes."""
    raw = read_limited(path, MAX_DATA_BYTES, lambda m: DataError(path, m),
                       noun="a measurement file", expected="the measurements must be a CSV file")
    if b"\0" in raw:
        raise DataError(path, "not a CSV file (binary data)")
    try:
        return raw, raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise DataError(path, f"not a CSV file (not UTF-8 text: byte {exc.start})") from None


def _header_name(path: str, text: str, lineno: int) -> str:
    """A header field as a column name: lower case, a unit in brackets checked."""
    m = re.fullmatch(r"\s*([^\[\(]*?)\s*(?:[\[\(]\s*([^\]\)]*?)\s*[\]\)])?\s*", text)
    name = (m.group(1) if m else text).strip().lower()
    unit = m.group(2) if m else None
    if unit is not None and name in _UNITS and unit.lower() not in _UNITS[name]:
        raise DataError(path, f"line {lineno}: column {text.strip()!r} must be in "
                        f"{_UNIT_TEXT[name]}, not {unit!r} (convert it before the fit)")
    return name


@dataclass(frozen=True)
class _Table:
    """A measurement file's header and where its data rows are.

    ``start`` is the physical line (0-based) after the header, ``body`` the bytes of the
    data rows when the vectorised reader may parse them (:func:`_fast_body`), else None
    and ``text`` the file's text (for the exact reader; decoded again from ``raw`` if a
    value sends the vectorised reader's rows there).
    """

    path: str
    names: list[str]
    hline: int
    rows: int
    start: int
    raw: bytes = field(repr=False)
    text: str | None = field(repr=False)
    body: memoryview | None = field(repr=False)


def _physical_lines(text: str, start: int = 0) -> Iterator[str]:
    """``text.splitlines()[start:]``, produced 1 MiB at a time (each piece ends at a
    ``\\n``, which ends a line for splitlines too, so the lines are the same)."""
    pos, n = 0, len(text)
    while pos < n:
        end = text.find("\n", min(pos + _LINES_CHUNK, n - 1))
        end = n if end < 0 else end + 1
        lines = text[pos:end].splitlines()
        if start >= len(lines):
            start -= len(lines)
        else:
            yield from lines[start:]
            start = 0
        pos = end


def _skipped(fields: list[str]) -> bool:
    """A blank record, or a comment (its first field starts with ``#``)."""
    if not fields:
        return True
    first = fields[0].lstrip()
    return first.startswith("#") if first else not "".join(fields).strip()


def _records(path: str, rd, first: int = 1) -> Iterator[tuple[int, list[str]]]:
    """The records (line number, fields) of the :func:`csv.reader` ``rd``, numbered
    from ``first``, blank lines and comments left out; a row :mod:`csv` refuses (a
    field over ``csv.field_size_limit()``) is a DataError."""
    lineno = first - 1
    try:
        for lineno, fields in enumerate(rd, first):
            if not _skipped(fields):
                yield lineno, fields
    except csv.Error as exc:
        raise DataError(path, f"line {lineno + 1}: not a CSV row ({exc})") from None


def _read_table(path: str, expected: str) -> _Table:
    """The header (names) of a CSV file and the count of its data rows, every row
    checked for its number of fields. Blank lines and lines starting with ``#`` are
    skipped. ``expected`` describes the columns (for the messages)."""
    raw, text = _read_text(path)
    rd = csv.reader(_physical_lines(text))
    header = next(_records(path, rd), None)
    if header is None:
        raise DataError(path, f"empty: no header line (expected the columns {expected})")
    hline, hfields = header
    if len(hfields) < 2:
        shown = hfields[0].strip()[:40] if hfields else ""
        raise DataError(path, f"not a CSV table: line {hline} ({shown!r}) is no "
                        f"comma-separated header; expected the columns {expected}")
    names = [_header_name(path, f, hline) for f in hfields]
    seen = set()
    for n in names:
        if n and n in seen:
            raise DataError(path, f"line {hline}: column {n!r} appears twice in the header")
        seen.add(n)
    start = rd.line_num                         # physical lines up to the header's end
    body, rows = _fast_body(raw, text, start, hline, len(names))
    if body is None:                            # the exact reader counts and checks
        rows = 0
        for lineno, fields in _records(path, rd, hline + 1):
            if len(fields) != len(names):
                raise DataError(path, f"line {lineno}: {len(fields)} values, the header "
                                f"(line {hline}) has {len(names)} columns")
            rows += 1
    return _Table(path=path, names=names, hline=hline, rows=rows, start=start, raw=raw,
                  text=None if body is not None else text, body=body)


def _fast_body(raw: bytes, text: str, start: int, hline: int,
               ncols: int) -> tuple[memoryview | None, int]:
    """The data rows' bytes and their count when each row is one line of ``ncols``
    comma-separated fields, none quoted, blank, a comment or over the csv field limit,
    in printable ASCII (and tabs, ``\\r\\n``); else ``(None, 0)``: the exact reader.

    Under these conditions :mod:`csv` would split each line at its commas, so the
    fields, the rows and their line numbers (``hline + 1`` on) are the same.
    """
    pos = 0
    for _ in range(start):                      # the header's end in the text
        pos = text.find("\n", pos) + 1
        if pos == 0:                            # the header is the last line
            return None, 0
    prefix = text[:pos]
    if hline != start or len(prefix.splitlines()) != start:   # a quoted line break, ...
        return None, 0
    bom = len(codecs.BOM_UTF8) if raw.startswith(codecs.BOM_UTF8) else 0
    body = memoryview(raw)[bom + len(prefix.encode("utf-8")):]
    tail = bytes(body[-4096:])                  # trailing blank lines and spaces
    blank = len(tail) - len(tail.rstrip(b" \t\r\n"))
    if blank == len(tail) and len(body) > len(tail):
        return None, 0                          # a long blank tail: the exact reader
    body = body[:len(body) - blank]
    if not body:
        return body, 0
    lines = _line_check(np.frombuffer(body, np.uint8), ncols)
    return (body, lines) if lines else (None, 0)


def _line_check(arr: np.ndarray, ncols: int) -> int:
    """The number of lines of ``arr`` (bytes, no final newline) when every line has
    ``ncols - 1`` commas, is at most ``csv.field_size_limit()`` bytes long, has no byte
    of :data:`_SLOW_BYTES` and a ``\\r`` only before its ``\\n``; else 0. Works through
    the bytes 8 MiB at a time."""
    limit = csv.field_size_limit()
    lines, commas, last_nl, at_nl = 0, 0, -1, 0
    for a in range(0, arr.size, _CHECK_CHUNK):
        seg = arr[a:a + _CHECK_CHUNK]
        if _SLOW_BYTES[seg].any():
            return 0
        cr = np.flatnonzero(seg == 13) + a
        if cr.size and (cr[-1] + 1 >= arr.size or (arr[cr + 1] != 10).any()):
            return 0
        nl = np.flatnonzero(seg == 10) + a
        cm = np.flatnonzero(seg == 44)
        cum = commas + np.searchsorted(cm + a, nl)  # commas before each newline
        per = np.diff(cum, prepend=at_nl)
        ends = np.diff(nl, prepend=last_nl)
        if (per != ncols - 1).any() or (ends.size and ends.max() - 1 > limit):
            return 0
        if nl.size:
            last_nl, at_nl = int(nl[-1]), int(cum[-1])
        commas += cm.size
        lines += nl.size
    if commas - at_nl != ncols - 1 or arr.size - last_nl - 1 > limit:   # the last line
        return 0
    return lines + 1


def _value(name: str, s: str) -> tuple[float, str | None]:
    """The field ``s`` of column ``name`` as a measured value, and None; or 0 and why it
    is not one (empty, not a number, not finite, larger than ``_MAX_ABS`` allows)."""
    s = s.strip()
    if not s:
        return 0.0, "empty value"
    try:
        v = float(s)
    except ValueError:
        return 0.0, f"{s[:40]!r} is not a number"
    if not math.isfinite(v):
        return 0.0, f"{s!r} is not a finite number"
    if abs(v) > _MAX_ABS.get(name, 1e10):
        return 0.0, (f"{s[:40]} is larger in magnitude than a measurement may be "
                     f"({_MAX_ABS.get(name, 1e10):g}"
                     f"{' ' + _UNIT_TEXT[name] if name in _UNIT_TEXT else ''})")
    return v, None


def _columns(table: _Table, wanted: list[str]) -> tuple[dict, np.ndarray, dict]:
    """The columns ``wanted`` as float arrays, each row's line number, and for a column
    with a value that is not a finite number within ``_MAX_ABS``, the message of its
    first such value (``line L, column C: ...``): the caller raises them in its order.

    The vectorised parse (:func:`numpy.loadtxt` over the bytes :func:`_fast_body`
    found regular) is used when it finds every value good; otherwise the exact
    reader, row by row, gives the values and the messages.
    """
    if table.body is not None:
        found = _loadtxt(table, wanted)
        if found is not None:
            lines = np.arange(table.hline + 1, table.hline + 1 + table.rows)
            return found, lines, {}
    spec = [(c, table.names.index(c), _MAX_ABS.get(c, 1e10), array("d")) for c in wanted]
    lines, errors = array("q"), {}
    text = table.raw.decode("utf-8-sig") if table.text is None else table.text
    rd = csv.reader(_physical_lines(text, table.start))
    for lineno, fields in _records(table.path, rd, table.hline + 1):
        lines.append(lineno)
        for c, j, limit, out in spec:
            try:
                v = float(fields[j])
            except ValueError:
                v = math.nan
            if not abs(v) <= limit:             # not a number, not finite, too large
                v, why = _value(c, fields[j])
                if why is not None and c not in errors:
                    errors[c] = f"line {lineno}, column {c}: {why}"
            out.append(v)
        if wanted[0] in errors:                 # the first column's error comes first
            break
    vals = {c: out for c, _, _, out in spec}
    return ({c: np.frombuffer(v, dtype=float) for c, v in vals.items()},
            np.frombuffer(lines, dtype=np.int64), errors)


def _loadtxt(table: _Table, wanted: list[str]) -> dict | None:
    """The columns ``wanted`` of the regular data rows, or None when a value is not a
    finite number within ``_MAX_ABS`` (or not a number :func:`numpy.loadtxt` reads,
    which :func:`float` may still take: ``1_0``)."""
    idx = [table.names.index(c) for c in wanted]
    try:
        a = np.loadtxt(io.BytesIO(table.body), delimiter=",", usecols=idx, comments=None,
                       quotechar=None, ndmin=2, encoding="ascii", dtype=float)
    except ValueError:
        return None
    if a.shape != (table.rows, len(wanted)):
        return None
    out = {}
    for k, c in enumerate(wanted):
        v = np.ascontiguousarray(a[:, k])
        if not (np.isfinite(v).all() and np.abs(v).max() <= _MAX_ABS.get(c, 1e10)):
            return None
        out[c] = v
    return out


_STEADY_COLUMNS = "velocity [rad/s] and torque [N m] (or current [A] with a CONFIG's Kt)"
_TRANSIENT_COLUMNS = "time [s], voltage [V], velocity [rad/s], current [A]"


def read_steady_state(path: str | os.PathLike[str], Kt: float | None = None, *,
                      config_name: str | None = None) -> SteadyStateData:
    """Read constant-velocity runs from a CSV file.

    Parameters
    ----------
    path : path
        CSV with a header line naming the columns ``velocity`` [rad/s] and either
        ``torque`` [N·m] or ``current`` [A] (other columns are ignored, but ``time``
        is refused; a header may carry the unit in brackets, ``velocity [rad/s]``,
        which is then checked). Lines starting with ``#`` and blank lines are skipped.
    Kt : float, optional
        Torque constant [N·m/A]: needed when the file gives ``current``
        (torque = Kt · current).
    config_name : str, optional
        Where Kt came from, for the messages.

    Returns
    -------
    SteadyStateData

    Raises
    ------
    DataError
        The file does not exist or is no CSV table; it has a ``time`` column (an
        open-loop run: :func:`read_transient`); a column is missing (or both
        ``torque`` and ``current`` are given); a value is not a finite number (the line
        and column are named); a velocity is 0; current without Kt; more than
        :data:`MAX_RUNS` rows.

    Notes
    -----
    Plain rows of numbers are parsed by :func:`numpy.loadtxt` (about 1 s for 64 MiB),
    others (quotes, comments between the rows, a bad value) by :mod:`csv` row by row
    (:func:`_columns`); both give the same numbers.
    """
    p = str(path)
    table = _read_table(p, _STEADY_COLUMNS)
    names = table.names
    if "time" in names:
        raise DataError(p, "a 'time' column: this looks like an open-loop run (one row per "
                        "sample, a transient), not constant-velocity runs; fit it with "
                        "--transient and the CONFIG, or remove the column if each row is "
                        "a run")
    if "velocity" not in names:
        raise DataError(p, f"no column 'velocity' (the header has: {', '.join(names)}); "
                        f"expected {_STEADY_COLUMNS}")
    has_t, has_i = "torque" in names, "current" in names
    if has_t and has_i:
        raise DataError(p, "both a 'torque' and a 'current' column: keep one (torque "
                        "[N m], or current [A] converted with the CONFIG's Kt)")
    if not (has_t or has_i):
        raise DataError(p, f"no column 'torque' or 'current' (the header has: "
                        f"{', '.join(names)}); expected {_STEADY_COLUMNS}")
    if has_i and Kt is None:
        raise DataError(p, "the column 'current' [A] needs the torque constant: give a "
                        "CONFIG (its motor.Kt converts current to torque, torque = Kt "
                        "current), or measure torque")
    if not table.rows:
        raise DataError(p, "no data rows (only the header)")
    if table.rows > MAX_RUNS:
        raise DataError(p, f"{table.rows} rows: more constant-velocity runs than a fit "
                        f"takes ({MAX_RUNS}); give one row per run (its mean velocity and "
                        "torque), not every sample")
    wanted = ["velocity", "torque" if has_t else "current"]
    cols, lines, errors = _columns(table, wanted)
    for c in wanted:
        if c in errors:
            raise DataError(p, errors[c])
    w, y = cols[wanted[0]], cols[wanted[1]]
    zero = np.flatnonzero(w == 0.0)
    if zero.size:
        raise DataError(p, f"line {lines[zero[0]]}, column velocity: 0 rad/s is no "
                        "constant-velocity run (at rest the friction is not a point of the "
                        "steady-state curve): remove the row")
    if has_i:
        y = y * float(Kt)
    return SteadyStateData(velocity=w, torque=y, source="torque" if has_t else "current",
                           Kt=None if has_t else float(Kt), path=p, lines=lines)


def read_transient(path: str | os.PathLike[str]) -> TransientData:
    """Read an open-loop run: columns ``time`` [s], ``voltage`` [V], ``velocity``
    [rad/s], ``current`` [A], one row per sample, time strictly increasing.

    Raises
    ------
    DataError
        As :func:`read_steady_state`; also time not increasing (naming the line).
    """
    p = str(path)
    table = _read_table(p, _TRANSIENT_COLUMNS)
    wanted = ["time", "voltage", "velocity", "current"]
    for c in wanted:
        if c not in table.names:
            raise DataError(p, f"no column {c!r} (the header has: {', '.join(table.names)}); "
                            f"expected {_TRANSIENT_COLUMNS}")
    if not table.rows:
        raise DataError(p, "no data rows (only the header)")
    cols, lines, errors = _columns(table, wanted)
    if "time" in errors:
        raise DataError(p, errors["time"])
    t = cols["time"]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        k = bad[0] + 1
        raise DataError(p, f"line {lines[k]}, column time: {t[k]:.9g} s is not after "
                        f"the previous sample ({t[k - 1]:.9g} s): time must increase")
    for c in wanted[1:]:
        if c in errors:
            raise DataError(p, errors[c])
    return TransientData(time=t, voltage=cols["voltage"], velocity=cols["velocity"],
                         current=cols["current"], path=p)


# -- the result ------------------------------------------------------------------------

@dataclass(frozen=True)
class FitResult:
    """A fitted parameter set with its uncertainty.

    Attributes
    ----------
    kind : str
        ``"steady-state"`` or ``"transient"``.
    model : str
        The friction model.
    names : tuple of str
        The fitted parameters, in the order of ``covariance``.
    params : dict
        Fitted values (SI units, as the config's keys).
    stderr : dict
        Standard error σ of each fitted parameter (NaN for one held at a bound).
    covariance : ndarray (p, p)
        Their covariance matrix (``stderr`` is the square root of its diagonal).
    residual_rms : float
        RMS of the torque residuals [N·m] (transient: of the windows' mean torque).
    residual_rel : float
        ``residual_rms`` over the RMS of the measured torque.
    n_points : int
        Rows (steady state) or windows (transient) fitted.
    toml : str
        The TOML snippet (``[friction]``; transient: ``[motor]``) the config accepts.
    fixed : dict
        Values the fit used but did not fit (transient: Kt, Fs, ws, delta from the
        config).
    by_direction : dict
        Mean residual [N·m] of the runs with ω > 0 (``"positive"``) and ω < 0
        (``"negative"``), measured minus model, folded to the direction of motion and
        weighted by the robust loss: a difference between the two is friction the odd
        model cannot hold (asymmetry).
    at_bound : tuple of str
        Parameters held at a bound (Fs = Fc, Fv = 0, ...): their σ is not defined.
    outliers : tuple of int
        Indices (into the data arrays; transient: into the windows) of the points whose
        residual is beyond 5 robust standard deviations (the robust loss gives them a
        weight below 0.27).
    warnings : tuple of str
        Poorly determined parameters and what would determine them; residuals that are
        systematic along the speed (a runs test on their signs, z < RUNS_Z_LIMIT: the
        model does not fit the curve's shape).
    f_scale : float
        The robust loss's scale [N·m]: residuals well below it count as in ordinary
        least squares.
    extra : dict
        Transient: ``windows``, ``window_s``, ``min_speed``, ``velocity_noise``,
        ``electrical`` (Ra and Ke fitted from the voltage, a check of Kt).
    """

    kind: str
    model: str
    names: tuple[str, ...]
    params: dict
    stderr: dict
    covariance: np.ndarray
    residual_rms: float
    residual_rel: float
    n_points: int
    toml: str
    fixed: dict = field(default_factory=dict)
    by_direction: dict = field(default_factory=dict)
    at_bound: tuple[str, ...] = ()
    outliers: tuple[int, ...] = ()
    warnings: tuple[str, ...] = ()
    f_scale: float = 0.0
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-serialisable form (a σ that is not defined is ``None``)."""
        def num(v):
            return None if not math.isfinite(v) else float(v)
        cov = [[num(v) for v in row] for row in np.asarray(self.covariance)]
        return {"kind": self.kind, "model": self.model, "names": list(self.names),
                "params": {k: float(v) for k, v in self.params.items()},
                "stderr": {k: num(v) for k, v in self.stderr.items()},
                "covariance": cov,
                "residual": {"rms": self.residual_rms, "relative": self.residual_rel,
                             "by_direction": dict(self.by_direction)},
                "n_points": self.n_points, "fixed": dict(self.fixed),
                "at_bound": list(self.at_bound), "outliers": list(self.outliers),
                "f_scale": self.f_scale, "warnings": list(self.warnings),
                "toml": self.toml, **({"extra": self.extra} if self.extra else {})}


# -- the least-squares core -----------------------------------------------------------

@dataclass(frozen=True)
class _Solved:
    x: np.ndarray
    cov: np.ndarray          # of x
    r: np.ndarray            # raw residuals at x
    active: np.ndarray       # bool: x at a bound
    f_scale: float
    weights: np.ndarray      # the robust loss's IRLS weights at x
    outliers: np.ndarray     # bool: |r| > 5 robust standard deviations (5 c / 3)


def _robust_solve(fun, jac, starts, lower, upper,
                  progress: Callable[[int, int], None] | None = None) -> _Solved:
    """Robust bounded least squares from several starts.

    Stage 1: ordinary least squares from every start; the best is kept and its
    residuals give the noise scale s = 1.4826 · MAD. Stage 2: the ``cauchy`` loss
    ρ(u) = ln(1 + u²), u = r/c, with c = ``f_scale`` = 3 s, from there. Cauchy is
    redescending: a gross outlier's influence falls to zero (with ``soft_l1`` it stays
    at c, which moves the fit and inflates σ); residuals within c count almost as in
    ordinary least squares. Should the robust stage end at a higher robust cost than it
    started from (an uphill step on a badly scaled Jacobian), its start is kept. The
    covariance is the M-estimator (Huber) form of
    s²(JᵀJ)⁻¹ at the solution, over the parameters not held at a bound.
    ``progress(done, total)`` is called after each start and after the robust stage.
    """
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    starts = list(starts)
    total = len(starts) + 1
    best = None
    for k, x0 in enumerate(starts):
        x0 = np.clip(np.asarray(x0, float), lower, upper)
        res = least_squares(fun, x0, jac=jac, bounds=(lower, upper), x_scale="jac",
                            method="trf", max_nfev=_MAX_NFEV)
        if best is None or res.cost < best.cost:
            best = res
        if progress is not None:
            progress(k + 1, total)
    r1 = fun(best.x)
    s = 1.4826 * float(np.median(np.abs(r1 - np.median(r1))))
    if not s > 0:
        s = float(np.sqrt(np.mean(r1 * r1))) or 1e-300
    c = 3.0 * s
    res = least_squares(fun, best.x, jac=jac, bounds=(lower, upper), x_scale="jac",
                        method="trf", loss="cauchy", f_scale=c, max_nfev=_MAX_NFEV)
    if not res.cost <= 0.5 * c * c * float(np.sum(np.log1p((r1 / c) ** 2))):
        # the robust stage went uphill (scipy's trf can, on a badly scaled Jacobian: a
        # coulomb-viscous fit at delta = 10, Fv ~ 1e-23 jumped to a residual of 1e10
        # times the torque): keep its start, the best ordinary fit
        res = best
    if progress is not None:
        progress(total, total)
    x = res.x
    r = fun(x)
    J = jac(x)
    n, p = J.shape
    active = res.active_mask != 0         # held at a bound by the data
    u = r / c
    psi = u / (1.0 + u * u)                         # ψ(u) = ρ'(u)/2 of cauchy
    dpsi = (1.0 - u * u) / (1.0 + u * u) ** 2       # ψ'(u)
    free = ~active
    pf = int(free.sum())
    cov = np.full((p, p), np.nan)
    if pf:
        dof = max(n - pf, 1)
        scale = c * c * float(np.sum(psi * psi)) / dof / (float(np.mean(dpsi)) ** 2)
        idx = np.flatnonzero(free)
        # a parameter whose 100 % change moves the residuals (in units of the torque
        # scale) by less than 1e-8 is not determined by the data: infinite variance
        colnorm = np.sqrt(np.sum(J[:, idx] ** 2, axis=0))
        effect = colnorm * np.maximum(np.abs(x[idx]), 1e-300)
        seen = effect > 1e-8 * max(float(effect.max()), 1e-300)
        cov[np.ix_(idx, idx)] = np.inf
        sub = idx[seen]
        if sub.size:
            Jf = J[:, sub] / colnorm[seen]
            # (JᵀJ)⁻¹ through the SVD of the column-scaled Jacobian (well conditioned);
            # a parameter with a share in a direction the data do not determine gets an
            # infinite variance, the others their variance with it held (pseudo-inverse)
            _, sv, vt = np.linalg.svd(Jf, full_matrices=False)
            null = sv <= 1e-10 * sv[0]
            inv = (vt[~null].T / sv[~null] ** 2) @ vt[~null] / np.outer(colnorm[seen],
                                                                         colnorm[seen])
            if null.any():
                undetermined = np.any(np.abs(vt[null]) > 1e-6, axis=0)
                inv[undetermined, :] = np.inf
                inv[:, undetermined] = np.inf
            cov[np.ix_(sub, sub)] = scale * inv
    w = 1.0 / (1.0 + u * u)                         # the IRLS weights
    return _Solved(x=x, cov=cov, r=r, active=active, f_scale=c, weights=w,
                   outliers=np.abs(u) > 5.0 / 3.0)


def _fmt(v: float) -> str:
    """A value for the TOML snippet: 8 significant digits, a valid TOML float."""
    s = f"{v:.8g}"
    if not re.search(r"[.eEn]", s):
        s += ".0"
    elif "e" in s and "." not in s.split("e")[0]:
        a, b = s.split("e")
        s = f"{a}.0e{b}"
    return s


def _sigma_text(v: float, s: float) -> str:
    if not math.isfinite(s):
        return "at its bound"
    return f"+- {s:.2g}" + (f" ({100 * s / abs(v):.2g} %)" if v else "")


def friction_toml(model: str, params: dict, *, stderr: dict | None = None,
                  sign: str | None = None, sign_gain: float | None = None,
                  comment: str = "") -> str:
    """The ``[friction]`` table of a config with ``params``.

    Parameters
    ----------
    model : str
    params : dict
        Values of ``FRICTION_MODELS[model].params`` (8 significant digits are written).
    stderr : dict, optional
        Written as a comment beside each value.
    sign, sign_gain : optional
        Written when given; otherwise a comment says they are the design's choice.
    comment : str
        Comment lines (without ``#``) after the table header.
    """
    lines = ["[friction]"]
    lines += [f"# {c}" for c in comment.splitlines() if c.strip()]
    lines.append(f'model = "{model}"')
    for k in FRICTION_MODELS[model].params:
        if k not in params:
            continue
        note = _PARAM_UNITS[k]
        if stderr is not None and k in stderr:
            note = (note + ", " if note else "") + _sigma_text(params[k], stderr[k])
        lines.append(f"{k} = {_fmt(params[k])}" + (f"    # {note}" if note else ""))
    if sign is not None:
        lines.append(f'sign = "{sign}"')
        if sign == "smooth" and sign_gain is not None:
            lines.append(f"sign_gain = {_fmt(sign_gain)}    # s/rad: the design's choice,"
                         " not fitted")
    else:
        lines.append("# sign, sign_gain: the design's choice, not fitted (default smooth, "
                     "500; keep (sign_gain/2) Fs/J below 1/sample_time)")
    return "\n".join(lines) + "\n"


def motor_toml(motor: dict, *, stderr: dict | None = None, comment: str = "") -> str:
    """The ``[motor]`` table with ``motor`` (J, Kt, Ke, Ra, La) and σ comments."""
    units = {"J": "kg m^2", "Kt": "N m/A", "Ke": "V s/rad", "Ra": "ohm", "La": "H"}
    lines = ["[motor]"] + [f"# {c}" for c in comment.splitlines() if c.strip()]
    for k in ("J", "Kt", "Ke", "Ra", "La"):
        note = units[k]
        if stderr is not None and k in stderr:
            note += ", " + _sigma_text(motor[k], stderr[k])
        lines.append(f"{k} = {_fmt(motor[k])}    # {note}")
    return "\n".join(lines) + "\n"


def _warnings(names, params, stderr, at_bound) -> tuple[str, ...]:
    out = []
    for k in names:
        s = stderr[k]
        v = params[k]
        if k in at_bound:
            out.append(f"{k} is held at its bound ({_fmt(v)}): the data do not support a "
                       f"larger value; its sigma is not defined")
        elif not math.isfinite(s) or (v != 0 and s > 0.5 * abs(v)) or (v == 0 and s > 0):
            rel = "undetermined" if not math.isfinite(s) else (
                f"sigma = {100 * s / abs(v):.0f} % of the value" if v else "sigma > value")
            out.append(f"{k} is poorly determined by these data ({rel}): add "
                       f"{_HINTS.get(k, 'more data')}")
    return tuple(out)


def _by_direction(r: np.ndarray, sgn: np.ndarray, weights: np.ndarray) -> dict:
    """Mean residual per direction of motion, weighted by the robust loss (an outlier
    does not shift it); 0 for a direction without points."""
    out = {}
    for name, m in (("positive", sgn > 0), ("negative", sgn < 0)):
        wsum = float(np.sum(weights[m]))
        out[name] = float(np.sum(weights[m] * r[m]) / wsum) if wsum > 0 else 0.0
    return out


def _runs_z(r: np.ndarray) -> float:
    """Wald–Wolfowitz runs test on the signs of ``r`` (in the order given): z of the
    number of runs of one sign against independent noise (z ≪ 0: long runs, the
    residuals follow a shape the model misses). 0 when it cannot be computed."""
    s = r[r != 0] > 0
    n1, n2 = int(s.sum()), int((~s).sum())
    n = n1 + n2
    if n1 == 0 or n2 == 0 or n < 3:
        return 0.0
    runs = 1 + int(np.sum(s[1:] != s[:-1]))
    mean = 2.0 * n1 * n2 / n + 1.0
    var = 2.0 * n1 * n2 * (2.0 * n1 * n2 - n) / (n * n * (n - 1.0))
    return (runs - mean) / math.sqrt(var) if var > 0 else 0.0


#: runs-test z below which the residuals are called systematic (one-sided p ≈ 0.001)
RUNS_Z_LIMIT = -3.0


# -- steady state ----------------------------------------------------------------------

def min_points(model: str) -> int:
    """Rows a steady-state fit of ``model`` needs: its parameters + MIN_EXTRA_POINTS."""
    return len(FRICTION_MODELS[model].params) + MIN_EXTRA_POINTS


def _check_steady(velocity: np.ndarray, torque: np.ndarray, model: str, where: str) -> None:
    n = velocity.size
    p = len(FRICTION_MODELS[model].params)
    need = min_points(model)
    if n < need:
        raise DataError(where, f"{n} runs: too few for the {model} model ({p} parameters);"
                        f" it needs at least {need} (parameters + {MIN_EXTRA_POINTS} for "
                        f"the residual), at least {MIN_PER_DIRECTION} in each direction")
    pos, neg = int(np.sum(velocity > 0)), int(np.sum(velocity < 0))
    if min(pos, neg) < MIN_PER_DIRECTION:
        which = "positive" if neg < MIN_PER_DIRECTION else "negative"
        other = "negative" if which == "positive" else "positive"
        have = min(pos, neg)
        raise DataError(where, f"one direction only: {max(pos, neg)} runs with {which} "
                        f"velocity, {have} with {other}: measure both directions of motion "
                        f"(at least {MIN_PER_DIRECTION} runs each; the model is odd, "
                        "tau(-w) = -tau(w), and both are fitted together)")
    a = np.abs(velocity)
    distinct = np.unique(np.round(np.log(a), 6)).size
    if distinct < p + 1:
        lo, hi = float(a.min()), float(a.max())
        spread = (f"every run is at |velocity| = {lo:.6g} rad/s" if distinct == 1 else
                  f"only {distinct} different speeds |velocity| ({lo:.6g} to {hi:.6g} "
                  "rad/s)")
        raise DataError(where, f"no velocity spread: {spread}; the {model} model's {p} "
                        f"parameters need runs at {p + 1} different speeds at least")
    wrong = int(np.sum(torque * velocity < 0))
    if wrong > n // 2:
        raise DataError(where, f"the torque has the opposite sign of the velocity in {wrong}"
                        f" of {n} runs: the convention is torque (or current) positive when "
                        "it drives towards positive velocity, so at a constant velocity it "
                        "has the velocity's sign; flip the column's sign")


# the registry's functions continued to complex arguments near the real axis, for the
# complex-step derivative of a law: |z| as z sgn(Re z) (analytic there), exp and pow
_COMPLEX_FUNCTIONS = {"fabs": lambda z: z * np.sign(np.real(z)), "exp": np.exp,
                      "pow": np.power}
_COMPLEX_STEP = 1e-30          # the step h of ∂f/∂x = Im f(x + ih) / h: exact, no difference


def _law_params(model: str, x: np.ndarray) -> dict:
    """The law's parameters from the fit's coordinates x: (Fc, Fv, δᵥ), or
    (Fc, Fs − Fc, Fv, ωs[, δ]) for the Stribeck models (Fs ≥ Fc as a bound)."""
    if model == "coulomb-viscous":
        return {"Fc": x[0], "Fv": x[1], "delta": x[2]}
    out = {"Fc": x[0], "Fs": x[0] + x[1], "Fv": x[2], "ws": x[3]}
    if model == "stribeck-exp":
        out["delta"] = x[4]
    return out


def _to_params(model: str, x: np.ndarray) -> dict:
    return {k: float(v) for k, v in _law_params(model, x).items()}


def _fold_curve(model: str, a: np.ndarray) -> tuple[Callable, Callable]:
    """h(x) on the speeds a (:func:`tpgen.model.friction.folded_law` at
    :func:`_law_params`) and its Jacobian ∂h/∂x, one complex step per coordinate (exact
    to rounding)."""
    law = folded_law(model, _COMPLEX_FUNCTIONS)

    def h(x):
        return law(a, **_law_params(model, x))

    def dh(x):
        cols = []
        for k in range(x.size):
            xc = x.astype(complex)
            xc[k] += 1j * _COMPLEX_STEP
            cols.append(np.imag(law(a, **_law_params(model, xc))) / _COMPLEX_STEP)
        return np.column_stack(cols)
    return h, dh


def _steady_bounds(model: str) -> tuple[list[float], list[float]]:
    """Bounds of the fit's coordinates: every result a valid ``[friction]`` table."""
    ws_lo, ws_hi, _ = LIMITS["friction.ws"]
    d_lo, d_hi, _ = LIMITS["friction.delta"]
    big, fv_hi = LIMITS["friction.Fc"][1], LIMITS["friction.Fv"][1]
    if model == "coulomb-viscous":
        return [0.0, 0.0, d_lo], [big, fv_hi, d_hi]
    exp = model == "stribeck-exp"
    return ([0.0, 0.0, 0.0, ws_lo] + ([d_lo] if exp else []),
            [big, big, fv_hi, ws_hi] + ([d_hi] if exp else []))


def _propagate(T: np.ndarray, C: np.ndarray) -> np.ndarray:
    """T C Tᵀ where C may hold NaN (a parameter at a bound: no variance, taken as 0) and
    inf (an undetermined one: every result it enters is inf)."""
    undetermined = np.isinf(np.diag(C))
    Cf = np.where(np.isfinite(C), C, 0.0)
    Cf[undetermined, :] = Cf[:, undetermined] = 0.0
    out = T @ Cf @ T.T
    hit = np.any(T[:, undetermined] != 0, axis=1)
    out[hit, :] = out[:, hit] = np.inf
    return out


def _transform(model: str) -> np.ndarray:
    """d(params)/d(x): x = (Fc, Fs − Fc, Fv, ws[, delta]) for the Stribeck models."""
    if model == "coulomb-viscous":
        return np.eye(3)
    p = 4 if model == "stribeck-lorentz" else 5
    T = np.eye(p)
    T[1, 0] = 1.0                        # Fs = Fc + dF
    return T


def _starts(model: str, a: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    """Starting values from the folded curve y(a): Fc and Fv from a line through the
    upper half of the speeds, Fs from the low-speed peak, ws from where the excess
    over that line has fallen to half."""
    order = np.argsort(a)
    a, y = a[order], y[order]
    n = a.size
    hi = slice(n // 2, n) if n - n // 2 >= 3 else slice(0, n)
    A = np.column_stack([np.ones(a[hi].size), a[hi]])
    (c0, v0), *_ = np.linalg.lstsq(A, y[hi], rcond=None)
    ymax = float(np.max(np.abs(y))) or 1.0
    Fv0 = max(float(v0), 0.0)
    Fc0 = float(c0) if c0 > 0 else max(float(np.min(y)) * 0.5, 1e-6 * ymax)
    if model == "coulomb-viscous":
        A = np.column_stack([np.ones(n), a])
        (c1, v1), *_ = np.linalg.lstsq(A, y, rcond=None)
        Fc1 = float(c1) if c1 > 0 else Fc0
        return [np.array([Fc1, max(float(v1), 1e-12 * ymax), d]) for d in (1.0, 0.5, 2.0)]
    excess = y - Fc0 - Fv0 * a
    low = max(3, n // 4)
    peak = float(np.max(excess[:low]))
    dF0 = max(peak, 0.05 * Fc0, 1e-9 * ymax)
    half = np.flatnonzero(excess <= 0.5 * dF0)
    first = half[0] if half.size else n - 1
    ws0 = float(a[first]) if first > 0 else float(a[0])
    ws0 = min(max(ws0, float(a[0]) * 0.5), float(a[-1]))
    starts = []
    deltas = (1.0, 2.0) if model == "stribeck-exp" else (None,)
    for f in (1.0, 1 / 3, 3.0):
        for d in deltas:
            x = [Fc0, dF0, Fv0, ws0 * f] + ([d] if d is not None else [])
            starts.append(np.array(x))
    return starts


def fit_friction(velocity: ArrayLike, torque: ArrayLike, model: str = "stribeck-lorentz", *,
                 sign: str | None = None, sign_gain: float | None = None,
                 where: str = "data", source: str = "",
                 progress: Callable[[int, int], None] | None = None) -> FitResult:
    """Fit a friction model to steady-state runs (velocity, torque).

    Parameters
    ----------
    velocity : array_like (n,)
        ω of each constant-velocity run [rad/s], nonzero, both directions.
    torque : array_like (n,)
        The torque that holds it [N·m], with the velocity's sign.
    model : str
        One of :data:`IDENTIFY_MODELS`.
    sign, sign_gain : optional
        Only written into the TOML snippet (the config's choice for the design).
    where : str
        Names the data in messages (the file).
    source : str
        A comment line for the snippet (where the data came from).
    progress : callable, optional
        ``progress(done, total)`` over the fit's least-squares solves (the starts and
        the robust stage).

    Returns
    -------
    FitResult

    Raises
    ------
    DataError
        Too few runs (fewer than :func:`min_points`), one direction only (fewer than
        MIN_PER_DIRECTION in either), no velocity spread, non-finite values, the torque
        of the wrong sign in most runs.

    Notes
    -----
    At a constant velocity the motor torque equals the friction torque, so each run is
    one point of the curve τ_f(ω) (eqs. 5–7 of the paper, with the exact sign: the
    smooth sign of eq. 15 is the controller model's approximation near ω = 0, and
    ``sign_gain`` is a design parameter, not a property of the motor). The model is
    odd, so both directions are folded onto |ω| and fitted together: the residual of
    run i is sgn(ω_i) τ_i − h(|ω_i|) with h = τ_f on ω > 0, the law of
    :data:`~tpgen.model.friction.FRICTION_MODELS` (its Jacobian by complex step).

    The Stribeck models are fitted in x = (Fc, Fs − Fc, Fv, ωs[, δ]) with bounds
    Fc ≥ 0, Fs − Fc ≥ 0, Fv ≥ 0, ωs and δ within the config's ranges, so every result
    is a valid ``[friction]`` table. Robust loss ``cauchy`` with ``f_scale`` three
    robust standard deviations of the residuals of an ordinary fit (see
    :func:`_robust_solve`); several starts (ωs × 1/3, 1, 3; δ = 1 and 2; δᵥ = 1, 0.5,
    2), the best kept.

    σ: covariance C = κ (JᵀJ)⁻¹ over the parameters not held at a bound, J = ∂r/∂θ at
    the solution and κ = c² Σψ(r/c)² /(n − p) / (mean ψ'(r/c))², ψ(u) = u/(1 + u²)
    (Huber's M-estimator form; for residuals well below c it is s² = Σr²/(n − p), the
    ordinary residual variance). It is the spread the parameters would have over repeated
    measurement sets with the same noise, if the model is right and the runs' errors are
    independent; it does not include a systematic error of Kt (which scales every
    torque) or of the model.
    """
    w, tq = _steady_input(velocity, torque, model, where)
    a = np.abs(w)
    y = np.sign(w) * tq
    scale = float(np.sqrt(np.mean(y * y))) or 1.0    # residuals in units of the torque
    h, dh = _fold_curve(model, a)
    with np.errstate(over="ignore", under="ignore", invalid="ignore", divide="ignore"):
        sol = _robust_solve(lambda x: (y - h(x)) / scale, lambda x: -dh(x) / scale,
                            _starts(model, a, y), *_steady_bounds(model), progress)
        r = sol.r * scale
    if not np.all(np.isfinite(sol.x)) or not np.all(np.isfinite(r)):
        raise DataError(where, f"the {model} fit did not converge to finite values")
    return _steady_result(model, w, sol, r, scale, sign=sign, sign_gain=sign_gain,
                          source=source)


def _steady_result(model: str, w: np.ndarray, sol: _Solved, r: np.ndarray, scale: float,
                   *, sign: str | None, sign_gain: float | None, source: str) -> FitResult:
    """The steady-state fit's result: parameters, σ, warnings, the TOML snippet."""
    a = np.abs(w)
    names = FRICTION_MODELS[model].params
    params = _to_params(model, sol.x)
    cov, stderr, at_bound = _steady_sigma(model, sol)
    rms = float(np.sqrt(np.mean(r * r)))
    warn = (_shape_warnings(model, params, a, r)
            + _warnings(names, params, stderr, at_bound))
    head = (f"fitted by tpgen identify{' from ' + source if source else ''}: {w.size} runs,"
            f"\nresidual RMS {rms:.3g} N m ({100 * rms / scale:.3g} % of the RMS torque)")
    toml = friction_toml(model, params, stderr=stderr, sign=sign, sign_gain=sign_gain,
                         comment=head)
    return FitResult(kind="steady-state", model=model, names=tuple(names), params=params,
                     stderr=stderr, covariance=cov, residual_rms=rms,
                     residual_rel=rms / scale, n_points=int(w.size), toml=toml,
                     by_direction=_by_direction(r, np.sign(w), sol.weights),
                     at_bound=tuple(at_bound),
                     outliers=tuple(int(j) for j in np.flatnonzero(sol.outliers)),
                     warnings=warn, f_scale=sol.f_scale * scale)


def _steady_input(velocity: ArrayLike, torque: ArrayLike, model: str,
                  where: str) -> tuple[np.ndarray, np.ndarray]:
    """The runs as float arrays, checked (:func:`_check_steady`); InputError for an
    unknown model, DataError naming ``where`` for data that cannot be fitted."""
    if model not in IDENTIFY_MODELS:
        raise InputError("--model", f"unknown model {model!r}; expected one of "
                         f"{', '.join(IDENTIFY_MODELS)}")
    w = np.asarray(velocity, dtype=float).ravel()
    tq = np.asarray(torque, dtype=float).ravel()
    if w.shape != tq.shape:
        raise DataError(where, f"{w.size} velocities but {tq.size} torques")
    if not (np.all(np.isfinite(w)) and np.all(np.isfinite(tq))):
        raise DataError(where, "a velocity or torque is not a finite number")
    if np.any(w == 0):
        raise DataError(where, "a velocity is 0: no constant-velocity run")
    _check_steady(w, tq, model, where)
    return w, tq


def _steady_sigma(model: str, sol: _Solved) -> tuple[np.ndarray, dict, list[str]]:
    """The covariance in the parameters' units (from the fit's coordinates), each
    parameter's σ and those held at a bound (σ NaN; Fs = Fc + dF inherits dF's)."""
    cov = _propagate(_transform(model), sol.cov)
    names = FRICTION_MODELS[model].params
    xnames = ("Fc", "dF", "Fv", "ws", "delta") if model != "coulomb-viscous" else names
    at_bound = [{"dF": "Fs"}.get(xnames[i], xnames[i]) for i in np.flatnonzero(sol.active)]
    stderr = {}
    for i, k in enumerate(names):
        v = cov[i, i]
        stderr[k] = (float("nan") if k in at_bound else
                     float(np.sqrt(max(v, 0.0))) if np.isfinite(v) else float("inf"))
    for i, k in enumerate(names):
        if k in at_bound:
            cov[i, :] = cov[:, i] = np.nan
    return cov, stderr, at_bound


def _shape_warnings(model: str, params: dict, a: np.ndarray,
                    r: np.ndarray) -> tuple[str, ...]:
    """What the data say of the model's shape: a Stribeck drop below the slowest run
    (its excess over Fc there under 1e-3 of Fs − Fc: Fs and ωs undetermined), and
    residuals systematic along the speed (a runs test, z < :data:`RUNS_Z_LIMIT`)."""
    warn: tuple[str, ...] = ()
    if model != "coulomb-viscous" and params["Fs"] > params["Fc"]:
        g = magnitude_function(Friction(model, sign_gain=None, **params))
        excess = (float(g(np.array([a.min()]))[0]) - params["Fc"]) / (params["Fs"]
                                                                      - params["Fc"])
        if excess < 1e-3:
            warn = (f"the Stribeck drop lies below the slowest run (ws = "
                    f"{params['ws']:.3g} rad/s, slowest |velocity| {a.min():.3g} rad/s): Fs "
                    "and ws are not determined by these data; measure slower runs, or fit "
                    "--model coulomb-viscous",)
    z = _runs_z(r[np.argsort(a, kind="stable")])
    if z < RUNS_Z_LIMIT:
        others = ", ".join(m for m in IDENTIFY_MODELS if m != model)
        warn = (f"the residuals are systematic along the speed (runs test z = {z:.1f}: "
                f"long stretches of one sign): the {model} model does not follow the "
                f"curve's shape and its sigma understate the error; try --model "
                f"{others.replace(', ', ' or ')}",) + warn
    return warn


# -- the verdict on a fit -------------------------------------------------------------

def _shapes_curve(res: FitResult, k: str) -> bool:
    """Whether parameter ``k`` shapes the fitted curve: ωs and δ of a Stribeck term
    with Fs = Fc (to 1e-9) do not, nor δᵥ of coulomb-viscous with Fv = 0."""
    p = res.params
    if res.kind != "steady-state":
        return True
    if res.model != "coulomb-viscous" and k in ("ws", "delta"):
        return p["Fs"] - p["Fc"] > 1e-9 * p["Fs"]
    if res.model == "coulomb-viscous" and k == "delta":
        return p["Fv"] > 0          # however small: Fv |w|^10 bends the fast runs
    return True


def fit_refusal(res: FitResult) -> str | None:
    """Why a fit must not be used, or None.

    Parameters
    ----------
    res : FitResult

    Returns
    -------
    str or None
        The first reason that holds:

        * the residual RMS is above :data:`RESIDUAL_LIMIT` (50 %) of the RMS torque
          (not finite included): the model does not follow the data;
        * a parameter that shapes the curve ended within 0.1 % of a limit of the
          config's range (LIMITS: ωs 1e-6 to 1e6 rad/s, δ 0.01 to 10, Fc, Fs, Fv up to
          1e6, J 1e-9 to 1e4 kg m²): the range holds it, not the data. A physical zero
          (Fc = 0, Fv = 0, Fs = Fc) is no refusal, and neither is ωs or δ of a Stribeck
          term that vanished (Fs = Fc), or δᵥ with Fv = 0: they stay warnings;
        * the Jacobian is singular in a level parameter: Fc, Fv or J not at a bound
          with an infinite σ (a singular value of the column-scaled Jacobian below
          1e-10 of the largest, :func:`_robust_solve`). ωs and δ undetermined on a
          small hump are a warning only.
    """
    rel = res.residual_rel
    what = "torque" if res.kind == "steady-state" else "drive torque"
    if not (math.isfinite(rel) and rel <= RESIDUAL_LIMIT):
        return (f"its residual RMS {res.residual_rms:.3g} N m is {100 * rel:.3g} % of the "
                f"RMS {what} (the limit is {100 * RESIDUAL_LIMIT:.0f} %): the model does "
                "not follow these data")
    for k in res.names:
        lo, hi, unit = LIMITS[_RANGE_KEYS[k]]
        v = res.params[k]
        if any(e > 0 and abs(v - e) <= _RANGE_TOL * e for e in (lo, hi)) and \
                _shapes_curve(res, k):
            return (f"{k} = {v:.6g} ended at a limit of its range [{lo:g}, {hi:g}]"
                    f"{' ' + unit if unit else ''}: the range holds it there, not the data")
    for k in ("Fc", "Fv", "J"):
        if k in res.names and k not in res.at_bound and math.isinf(res.stderr[k]):
            return f"the fit's Jacobian is singular: {k} is not determined by these data"
    return None


def best_model(velocity: ArrayLike, torque: ArrayLike, *, exclude: str = "",
               where: str = "data") -> FitResult | None:
    """The fit of steady-state runs, among :data:`IDENTIFY_MODELS` other than
    ``exclude``, with the smallest relative residual that :func:`fit_refusal` accepts
    (None: no model fits; a model the runs are too few for, or whose fit fails
    numerically, is skipped)."""
    best = None
    for model in IDENTIFY_MODELS:
        if model == exclude:
            continue
        try:
            res = fit_friction(velocity, torque, model, where=where)
        except (DataError, ArithmeticError, RuntimeWarning):   # no suggestion from it
            continue
        if fit_refusal(res) is None and (best is None
                                         or res.residual_rel < best.residual_rel):
            best = res
    return best


def refusal_message(res: FitResult, data: SteadyStateData | TransientData) -> str | None:
    """The one line ``tpgen identify`` ends with (exit 1) when :func:`fit_refusal`
    refuses ``res``: the model, the reason and, for steady-state runs, the model of
    :func:`best_model` that fits them. None when the fit is accepted."""
    why = fit_refusal(res)
    if why is None:
        return None
    head = f"the {res.model} fit of {data.path} is refused, nothing written: {why}"
    if isinstance(data, TransientData):
        return (head + "; check the CONFIG's motor.Kt and its [friction] (fit the "
                "steady-state runs first), and that the run moves in both directions")
    best = best_model(data.velocity, data.torque, exclude=res.model, where=data.path)
    if best is None:
        others = ", ".join(m for m in IDENTIFY_MODELS if m != res.model)
        return (head + f"; no other model ({others}) fits these data either: check the "
                "columns (velocity [rad/s]; torque [N m] with the velocity's sign, or "
                "current [A] and the CONFIG's Kt)")
    return (head + f"; --model {best.model} fits them (residual "
            f"{100 * best.residual_rel:.3g} % of the RMS torque)")


# -- transient --------------------------------------------------------------------------

def _velocity_noise(w: np.ndarray) -> float:
    """Robust σ of white noise on ω from its second differences (variance 6σ²)."""
    if w.size < 5:
        return 0.0
    d2 = w[2:] - 2.0 * w[1:-1] + w[:-2]
    return 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6.0)


def _windows(t: np.ndarray, moving: np.ndarray, sgn: np.ndarray, W: int) -> list[tuple[int, int]]:
    """Windows [a, b] (inclusive sample indices) of W + 1 samples inside runs of
    consecutive moving samples of one sign; consecutive windows share no sample."""
    out = []
    n = t.size
    k = 0
    while k < n:
        if not moving[k]:
            k += 1
            continue
        e = k
        while e + 1 < n and moving[e + 1] and sgn[e + 1] == sgn[k]:
            e += 1
        a = k
        while a + W <= e:
            out.append((a, a + W))
            a += W + 1
        k = e + 1
    return out


def fit_transient(data: TransientData, Kt: float, friction: Friction, *,
                  motor: dict | None = None, window: float = TRANSIENT_WINDOW,
                  source: str = "",
                  progress: Callable[[int, int], None] | None = None) -> FitResult:
    """Fit J, Fc and Fv to an open-loop run (the paper's Fig. 7 experiment).

    Parameters
    ----------
    data : TransientData
    Kt : float
        Torque constant [N·m/A] (from the config).
    friction : Friction
        The config's friction: its model, sign, and the parameters that are kept
        (Fs, ωs, δ); Fc and Fv (those of them the model has) are fitted.
    motor : dict, optional
        The config's ``[motor]`` (J, Kt, Ke, Ra, La): the snippet is this table with J
        replaced, and La is used by the electrical check.
    window : float
        Integration window [s] (default 20 ms, at least 5 samples).
    progress : callable, optional
        As :func:`fit_friction`.

    Returns
    -------
    FitResult
        ``names`` J, then Fc and/or Fv; ``toml`` the ``[motor]`` table.

    Raises
    ------
    DataError
        Too few windows in motion (fewer than parameters + MIN_EXTRA_POINTS).

    Notes
    -----
    The mechanical equation J dω/dt = Kt i − τ_f(ω) is integrated over windows
    [t_a, t_b] that lie in motion (|ω| above ``min_speed`` and one sign throughout):

    .. math:: J\\,(\\omega_b - \\omega_a) + \\int_{t_a}^{t_b} \\tau_f(\\omega)\\,dt
              = K_t \\int_{t_a}^{t_b} i\\,dt

    (trapezoidal integrals over the samples), and the residual is the difference
    divided by t_b − t_a: the window's mean torque imbalance [N·m]. This is linear in
    (J, Fc, Fv). It needs no derivative of the noisy velocity (its noise enters once,
    through the two end samples, divided by the window length, instead of amplified by
    1/dt), and no simulation of the stick phases: an output-error fit would have to
    reproduce when the motor sticks and breaks away, where the steady-state friction
    curve does not hold and a small error in Fs shifts the whole later trajectory.
    At rest (|ω| below ``min_speed`` = max(5 σ_ω, the smooth sign's width 7.6/k)) the
    friction balances whatever torque is applied, so those samples are left out.
    Windows share no sample, so their errors are independent and the σ of
    :func:`fit_friction` apply (same robust loss, same covariance).

    ``extra["electrical"]`` fits Ra and Ke of u = Ra i + La di/dt + Ke ω the same way
    over every window (La kept): a Ke far from the config's Kt means Kt, and with it J,
    is off (in SI units Kt = Ke for a DC motor).
    """
    names = ("J",) + tuple(k for k in ("Fc", "Fv")
                           if k in FRICTION_MODELS[friction.model].params)
    mo = _motion_windows(data, friction, window, len(names) + MIN_EXTRA_POINTS, names)
    A, bvec, scale = _window_equations(data, friction, Kt, mo.wins, names)
    lower, upper = _transient_bounds(friction, names)
    with np.errstate(over="ignore", under="ignore", invalid="ignore", divide="ignore"):
        sol = _robust_solve(lambda x: (A @ x - bvec) / scale, lambda x: A / scale,
                            [_transient_start(A, bvec, lower, upper)], lower, upper,
                            progress)
    return _transient_result(data, friction, Kt, motor, source, names, mo, sol, scale)


def _transient_result(data: TransientData, friction: Friction, Kt: float,
                      motor: dict | None, source: str, names: tuple[str, ...],
                      mo: "_Motion", sol: _Solved, scale: float) -> FitResult:
    """The transient fit's result: J and the friction in this run, σ, warnings, the
    ``[motor]`` snippet and the electrical check."""
    r = sol.r * scale
    cov = sol.cov                        # in the parameters' units
    params = {n: float(v) for n, v in zip(names, sol.x)}
    at_bound = tuple(names[j] for j in np.flatnonzero(sol.active))
    stderr = {n: (float("nan") if n in at_bound else float(np.sqrt(max(cov[j, j], 0.0)))
                  if np.isfinite(cov[j, j]) else float("inf")) for j, n in enumerate(names)}
    rms = float(np.sqrt(np.mean(r * r)))
    sg = np.array([np.sign(data.velocity[a]) for a, _ in mo.wins])
    electrical = _electrical(data, mo.W, motor)
    warn = (_warnings(names, params, stderr, at_bound)
            + _transient_warnings(mo.dt, motor, electrical, Kt))
    head = (f"J fitted by tpgen identify --transient{' from ' + source if source else ''}: "
            f"{len(mo.wins)} windows of {_count(mo.W + 1)} samples in motion,\nresidual RMS "
            f"{rms:.3g} N m ({100 * rms / scale:.3g} % of the RMS drive torque)")
    fr_note = ", ".join(f"{n} = {params[n]:.4g} {_sigma_text(params[n], stderr[n])}"
                        for n in names[1:])
    if fr_note:
        head += f"\nfriction in this run: {fr_note}"
    return FitResult(kind="transient", model=friction.model, names=names, params=params,
                     stderr=stderr, covariance=cov, residual_rms=rms,
                     residual_rel=rms / scale, n_points=len(mo.wins),
                     toml=_transient_toml(params["J"], stderr["J"], motor, head),
                     fixed=_kept(friction, Kt), by_direction=_by_direction(sg * r, sg,
                                                                           sol.weights),
                     at_bound=at_bound,
                     outliers=tuple(int(j) for j in np.flatnonzero(sol.outliers)),
                     warnings=warn, f_scale=sol.f_scale * scale,
                     extra={"windows": len(mo.wins), "window_s": float(mo.W * mo.dt),
                            "min_speed": float(mo.min_speed),
                            "velocity_noise": mo.sigma_w, "electrical": electrical})


@dataclass(frozen=True)
class _Motion:
    """Where a transient run moves: its windows and how they were found."""

    wins: list               # (a, b) sample indices, W + 1 samples each
    W: int                   # samples per window, less one
    dt: float                # the median sample interval [s]
    sigma_w: float           # the velocity noise [rad/s]
    min_speed: float         # |ω| above which a sample is in motion [rad/s]


def _count(n: int) -> str:
    """A sample count for a message: exact up to a billion, else %g (a window of
    0.02 s at 1e-300 s steps is 2e+298 samples, not a 299-digit number)."""
    return str(n) if n < 10 ** 9 else f"{float(n):.3g}"


def _motion_windows(data: TransientData, friction: Friction, window: float, need: int,
                    names: tuple[str, ...]) -> _Motion:
    """The run's windows in motion (:func:`_windows`): |ω| above ``min_speed`` =
    max(5 σ_ω, the smooth sign's width 7.6/k), one sign throughout; DataError when
    fewer than ``need``."""
    t, w = data.time, data.velocity
    sigma_w = _velocity_noise(w)
    k = friction.sign_gain
    width = 0.0 if k is None else 2.0 * math.atanh(0.999) / k
    min_speed = max(5.0 * sigma_w, width)
    if min_speed == 0.0:
        min_speed = 1e-9 * max(float(np.max(np.abs(w))), 1e-300)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    W = max(5, int(round(window / dt))) if dt > 0 else 5
    wins = _windows(t, np.abs(w) > min_speed, np.sign(w), W)
    if len(wins) < need:
        raise DataError(data.path, f"only {len(wins)} windows of {_count(W + 1)} samples "
                        f"({window:g} s at the median step {dt:.3g} s) in motion "
                        f"(|velocity| > {min_speed:.3g} rad/s, one sign): the fit of "
                        f"{', '.join(names)} needs at least {need}; record a longer run, or "
                        "one that moves more")
    return _Motion(wins=wins, W=W, dt=dt, sigma_w=sigma_w, min_speed=min_speed)


def _window_equations(data: TransientData, friction: Friction, Kt: float, wins: list,
                      names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, float]:
    """The linear equations in (J, Fc, Fv) of the windows: per window Δω/T, the mean of
    each fitted friction term's basis, and on the right the mean drive torque less the
    kept friction; with the RMS drive torque that scales the residuals.

    The laws are linear in Fc and Fv, so :func:`~tpgen.model.friction.friction_torque`
    gives each basis: the kept part at Fc = Fv = 0, Fc's with Fc = 1 and Fv's with
    Fv = 1 (every other parameter 0, ωs and δ kept)."""
    t, w, i = data.time, data.velocity, data.current
    stribeck = friction.model in ("stribeck-lorentz", "stribeck-exp")

    def tau(**p):
        return friction_torque(replace(friction, **{"Fc": 0.0, "Fs": 0.0,
                                                                "Fv": 0.0, **p}), w)
    tau0 = tau(Fs=friction.Fs if stribeck else 0.0)      # the kept (Stribeck) part
    basis = {"Fc": tau(Fc=1.0), "Fv": tau(Fv=1.0)}

    def integ(v, a, b):
        seg_t, seg_v = t[a:b + 1], v[a:b + 1]
        return float(np.sum(0.5 * (seg_v[1:] + seg_v[:-1]) * np.diff(seg_t)))
    rows, rhs, drive = [], [], []
    for a, b in wins:
        T = float(t[b] - t[a])
        rows.append([(w[b] - w[a]) / T] + [integ(basis[n], a, b) / T for n in names[1:]])
        ki = Kt * integ(i, a, b) / T
        rhs.append(ki - integ(tau0, a, b) / T)
        drive.append(ki)
    return np.array(rows), np.array(rhs), float(np.sqrt(np.mean(np.square(drive)))) or 1.0


def _transient_bounds(friction: Friction,
                      names: tuple[str, ...]) -> tuple[list[float], list[float]]:
    """Bounds of (J, Fc, Fv): the config's ranges, and Fc ≤ Fs for the Stribeck laws."""
    stribeck = friction.model in ("stribeck-lorentz", "stribeck-exp")
    Fc_hi = friction.Fs if stribeck else LIMITS["friction.Fc"][1]
    lower = [LIMITS["motor.J"][0]] + [0.0] * (len(names) - 1)
    upper = [LIMITS["motor.J"][1]] + ([Fc_hi] if "Fc" in names else []) + (
        [LIMITS["friction.Fv"][1]] if "Fv" in names else [])
    return lower, upper


def _transient_start(A: np.ndarray, bvec: np.ndarray, lower: list[float],
                     upper: list[float]) -> np.ndarray:
    """The start: the ordinary least-squares solution (column-scaled), clipped to the
    bounds, with J off its lower bound."""
    colmax = np.max(np.abs(A), axis=0)
    colmax[colmax == 0] = 1.0
    x_ls, *_ = np.linalg.lstsq(A / colmax, bvec, rcond=None)
    x_ls = x_ls / colmax
    x0 = np.clip(x_ls, lower, upper)
    if not x0[0] > lower[0]:
        x0[0] = max(abs(x_ls[0]), 10 * lower[0])
    return x0


def _kept(friction: Friction, Kt: float) -> dict:
    """The values the transient fit used but did not fit: Kt, and Fs, ωs, δ of the
    config's law."""
    spec = FRICTION_MODELS[friction.model]
    stribeck = friction.model in ("stribeck-lorentz", "stribeck-exp")
    fixed = {"Kt": float(Kt)}
    for k in (("Fs", "ws") if stribeck else ()) + (("delta",) if "delta" in spec.params
                                                   else ()):
        fixed[k] = float(getattr(friction, k))
    return fixed


def _transient_warnings(dt: float, motor: dict | None, electrical: dict | None,
                        Kt: float) -> tuple[str, ...]:
    """Samples too far apart for the current's integral, and a back-EMF constant that
    contradicts Kt (J scales with it)."""
    warn = []
    if motor is not None and dt > 0.5 * motor["La"] / motor["Ra"]:
        tau_e = motor["La"] / motor["Ra"]
        warn.append(f"the samples are {dt:.3g} s apart, more than half the electrical time "
                    f"constant La/Ra = {tau_e:.3g} s: the current between samples is not "
                    f"linear, so its integral, and J with it, is off (about 1 % at "
                    f"dt = 2 La/Ra); record at {1 / (0.5 * tau_e):.3g} Hz or faster")
    if electrical is not None and electrical.get("Ke") is not None:
        ke, ske = electrical["Ke"], electrical["Ke_sigma"]
        if abs(ke - Kt) > max(5 * ske, 0.02 * Kt):
            warn.append(f"the run's back-EMF constant Ke = {ke:.4g} V s/rad differs from "
                        f"the config's Kt = {Kt:.4g} N m/A: J scales with Kt, check it")
    return tuple(warn)


def _transient_toml(J: float, sJ: float, motor: dict | None, head: str) -> str:
    """The ``[motor]`` snippet: the config's table with J replaced, or J alone."""
    if motor is None:
        return (f"[motor]\n# {head.replace(chr(10), chr(10) + '# ')}\nJ = "
                f"{_fmt(J)}    # kg m^2, {_sigma_text(J, sJ)}\n")
    return motor_toml(dict(motor, J=J), stderr={"J": sJ}, comment=head)


def _electrical(data: TransientData, W: int, motor: dict | None) -> dict | None:
    """Ra and Ke from u = Ra i + La di/dt + Ke ω over consecutive windows of the whole
    run (La kept from the config, or 0), ordinary least squares with σ."""
    t, u, w, i = data.time, data.voltage, data.velocity, data.current
    La = float(motor["La"]) if motor is not None else 0.0
    rows, rhs = [], []
    a = 0
    while a + W < t.size:
        b = a + W
        T = float(t[b] - t[a])
        seg = slice(a, b + 1)
        dts = np.diff(t[seg])

        def integ(v):
            return float(np.sum(0.5 * (v[seg][1:] + v[seg][:-1]) * dts))
        rows.append([integ(i) / T, integ(w) / T])
        # the voltage is held from each sample to the next (zero-order hold)
        rhs.append(float(np.sum(u[a:b] * dts)) / T - La * (i[b] - i[a]) / T)
        a = b + 1
    if len(rows) < 2 + MIN_EXTRA_POINTS:
        return None
    A, y = np.array(rows), np.array(rhs)
    colmax = np.max(np.abs(A), axis=0)
    if np.any(colmax == 0):
        return None
    x, *_ = np.linalg.lstsq(A / colmax, y, rcond=None)
    x = x / colmax
    r = y - A @ x
    dof = max(len(rows) - 2, 1)
    s2 = float(r @ r) / dof
    An = A / colmax
    try:
        cov = s2 * np.linalg.inv(An.T @ An) / np.outer(colmax, colmax)
    except np.linalg.LinAlgError:
        return None
    out = {"Ra": float(x[0]), "Ra_sigma": float(np.sqrt(max(cov[0, 0], 0.0))),
           "Ke": float(x[1]), "Ke_sigma": float(np.sqrt(max(cov[1, 1], 0.0))),
           "La_kept": La, "windows": len(rows)}
    if motor is not None:
        out["config"] = {"Ra": float(motor["Ra"]), "Ke": float(motor["Ke"])}
    return out
