"""Fixed-point plan stage: the typed plan — what the generator and the bit-exact model read.

:func:`tpgen.codegen.fixedpoint.plan_controller` builds a :class:`FixedPointPlan` once;
the templates render from its serialised form (:meth:`FixedPointPlan.to_dict`, the
``plan`` of ``manifest.json``, as acados renders from its JSON) and
:mod:`tpgen.codegen.bitexact` computes from the same object, so the two cannot drift
apart. :meth:`FixedPointPlan.from_dict` is the inverse (a manifest's ``plan``); it
raises :class:`PlanFormatError` on a malformed one and
:class:`tpgen.errors.FormatVersionError` on one of another :data:`PLAN_FORMAT`.

The serialised plan carries its format number (``format``). It changes whenever the
plan's fields or their meaning change (1: tpgen 0.1.0; 2: 0.2.0, integral action's
error format; 3: 0.3.0, the number itself recorded), so a module emitted by another tpgen is
refused with one line saying to emit it again, never read with other meanings.

Every number is an integer word or shift unless its name says otherwise; Q(f) means
value = word · 2^−f. All dataclasses are frozen and hold tuples: a plan is never
changed after it is built.
"""

from __future__ import annotations

import math

import dataclasses
from dataclasses import asdict, dataclass
from typing import Any

from ..errors import FormatVersionError

__all__ = ["Format", "InputFormat", "OutputFormat", "TableSide", "WeightTable", "Bounds",
           "IntegralFormat",
           "FixedPointPlan", "PlanFormatError", "PLAN_FORMAT", "HOST_DIGITS", "canonical", "round_up"]

#: The serialised plan's format number (see the module docstring): bump it whenever a
#: field of the plan or its meaning changes.
PLAN_FORMAT = 3

#: Significant digits of every double the host target prints (its gains and its table's
#: lines): the design's last digits depend on the BLAS kernel and the thread count
#: (~1e-15 relative), so the full repr would give other bytes on another machine.
HOST_DIGITS = 10


def canonical(v: float) -> float:
    """``v`` rounded to :data:`HOST_DIGITS` significant digits: the value the host target
    prints (``repr`` of the result is at most that long) and the plan records.

    A BLAS difference of ~1e-15 relative changes it only when v lies that close to a
    rounding boundary of the 10th digit (odds about 1e-5 per value); the host model
    differs from the design by at most 5e-11 relative.

    Examples
    --------
    >>> canonical(359.07320346354584), canonical(359.0732034635438)
    (359.0732035, 359.0732035)
    """
    return float(f"{float(v):.{HOST_DIGITS}g}")


def round_up(v: float, digits: int) -> float:
    """v ≥ 0 rounded up (toward +inf) to ``digits`` significant digits (a bound stays a
    bound; a duration to suggest). Non-finite or non-positive v is returned as it is.

    Examples
    --------
    >>> round_up(0.06475129430133802, 6), round_up(1.31, 2), round_up(1.3, 2)
    (0.0647513, 1.4, 1.3)
    """
    if not (math.isfinite(v) and v > 0):
        return v
    q = 10.0 ** (math.floor(math.log10(v)) - digits + 1)
    r = float(f"{math.ceil(v / q - 1e-9) * q:.{digits}g}")
    return r if r >= v else float(f"{r + q:.{digits}g}")


class PlanFormatError(ValueError):
    """A serialised plan lacks a field or has one of the wrong kind."""


@dataclass(frozen=True)
class Format:
    """A signal's word: value = word · 2^−frac_bits in a ``word_bits`` word; ``min`` and
    ``max`` the representable values [unit]."""

    name: str
    unit: str
    frac_bits: int
    word_bits: int
    min: float
    max: float


@dataclass(frozen=True)
class InputFormat(Format):
    """State input x[j]: a 31-bit word in Q(frac_bits), saturated to [sat_min, sat_max];
    ``declared_min``/``declared_max`` the range the config declared (or the default
    derived from simulations)."""

    declared_min: float
    declared_max: float
    sat_min: int
    sat_max: int


@dataclass(frozen=True)
class OutputFormat(Format):
    """The command u: an int32 in Q(frac_bits), saturated to ±sat_q (= u_max)."""

    sat_q: int


@dataclass(frozen=True)
class TableSide:
    """One side of a weight table's anchor.

    With d = word − center_q, the side holds the words with d ≥ 0 (``sign`` +1, a = d)
    or d < 0 (``sign`` −1, a = −d − 1: the one's complement d ^ (d >> 31)); a folded
    table has one side for every word. The cell index ``idx`` (see
    :class:`WeightTable`) falls from ``idx_last`` at a = 0 to ``idx_first`` at
    ``a_max``; cell idx is row ``first + idx − idx_first`` of the table and block word
    ``offset + idx · row_words`` of the constant block (the C index).
    """

    sign: int
    a_max: int
    idx_first: int
    idx_last: int
    first: int
    offset: int


@dataclass(frozen=True)
class WeightTable:
    """The weight table of one scheduling parameter (weights in Q30).

    Position: ``p = ((a · pos_mul) >> 32) + pos_add`` in Q(pos_frac) units of ``unit``
    (a/unit + origin, origin in [2^m, 2^(m+1))); cell and fraction:
    ``n = clz(p)``, ``nrm = p << n``, ``idx = (n << m) − (nrm >> t_shift)`` (t_shift = 31 − m),
    ``s = (int32)(nrm << m)`` — the octave [2^j, 2^(j+1)) of p in 2^m cells, s the
    position in the cell as a signed Q31 fraction: [0, 1) for an even cell
    (nrm bit 31 − m clear), [−1, 0) for an odd one, so a row's line is anchored at
    the cell's left end (even) or right end (odd).

    Rows (``table``, ``rows`` × ``row_words``): per weight w_1..w_{I−1} (the I-th is ONE
    minus the others) ``packed16``: one word R ≈ w(anchor) · 2^30 whose low 16 bits are
    the slope D (signed, Q15 per cell), w = R + ((s · D) >> 16) (SMLAWB); ``wide32``: two
    words A, D, w = A + ((s · D + RND32) >> 32) (SMMLAR). ``row_start``/``row_end``: the
    first and last a word of each row (on its side); ``float_table`` per row
    ``(start, 1/width, α_1, β_1, …)``: the unquantised lines w = α + β·(a − start)/width
    in the parameter's unit (the host target's table).

    A parameter with one weight has no rows (``is_constant``): its weight is ONE.

    ``max_weight_error`` is max |table − TP weight| over the reachable input words,
    measured bit-exactly at every knot of the two piecewise-linear functions (TP grid
    points, cell ends) and ±3 LSB around it: exact up to rounding. Between knots the
    error exceeds it by at most ``rounding_slack`` (input LSB × slope, twice: the one's
    complement; the truncated position; the interpolation rounding), which ``du_bound``
    adds. ``weight_tol`` is the budget the layout was chosen for.
    """

    suffix: str
    entries: int = 0
    bytes: int = 0
    max_weight_error: float = 0.0
    weight_tol: float = 0.0
    sides: tuple[TableSide, ...] = ()
    folded: bool = False
    center_q: int = 0
    center: float = 0.0
    m: int = 0
    t_shift: int = 31
    pos_mul: int = 0
    pos_add: int = 0
    pos_frac: int = 0
    unit: float = 0.0
    origin: float = 0.0
    row_format: str = "packed16"
    row_words: int = 0
    rows: int = 0
    cols: int = 0
    n_weights: int = 1
    weight_frac: int = 30
    table: tuple[tuple[int, ...], ...] = ()
    row_start: tuple[int, ...] = ()
    row_end: tuple[int, ...] = ()
    float_table: tuple[tuple[float, ...], ...] = ()
    grid: tuple[float, ...] = ()
    rounding_slack: float = 0.0
    mul_at: int = -1
    add_at: int = -1
    block_at: int = -1

    @property
    def is_constant(self) -> bool:
        return not self.rows

    def to_dict(self) -> dict:
        """JSON form; a constant table keeps only what describes it."""
        if self.is_constant:
            return {"entries": 0, "bytes": 0, "max_weight_error": 0.0, "sides": [],
                    "suffix": self.suffix}
        return _plain(asdict(self))


@dataclass(frozen=True)
class Bounds:
    """Interval bounds (absolute values, in LSB) of every intermediate over all
    saturated input words (:func:`tpgen.codegen.fixedpoint.prove`): the input words,
    the table positions p and weights w (per table), the blended gains K_j (every
    partial sum of G_j + Σ_r hi(w_r E_rj)), the u accumulator and u before saturation."""

    input_words: tuple[int, ...]
    positions: tuple[int, ...]
    weights: tuple[int, ...]
    gains: tuple[int, ...]
    u_acc: int
    u_pre_sat: int
    int64_limit: int
    table_step: tuple[int, ...]


@dataclass(frozen=True)
class IntegralFormat:
    """The integrator of the tracking error of measured state ``error_of`` (integral
    action). The law's last input is the integrator z; its input ``error_of`` is the
    error e, in its own format ``error``. Per sample,

        e = sat31(x[error_of]) − sat31(r)                        (``error``: int32, exact)
        z ← sat31(z + ((e · dz_mul + dz_rnd) >> dz_shift))   when u was not saturated

    so that z ≈ Σ Ts·e in Q(z's frac_bits): dz_mul · 2^−dz_shift = Ts · 2^(f_z − f_e),
    dz_mul in [2^30, 2^31).

    The error's format has the measured state's fractional bits in a 32-bit word: the
    difference of two 31-bit words lies in [−(2^31 − 1), 2^31 − 1], so e never clips
    for any state and reference word (and ``error.declared_min``/``max`` are the
    differences of the state's declared ends). |e · dz_mul| < 2^62, and |z + dz| < 2^62:
    int64 throughout.

    ``<name>_bumpless(st, x, r, u)`` (see :func:`tpgen.codegen.bitexact.bumpless`) sets
    z from the law's accumulator, which is affine in z: acc(z) = acc0 + K_z · z (K_z the
    blended gain of z, |K_z| ≤ 2^31 − 1 by the interval proof). With the command
    clamped to ±U and written as the target acc* = u · 2^32 + ``bump_center``
    (``bump_center`` = 2^31 − RND32, the middle of the accumulators that round to u),
    z = round(n / K_z), n = acc* − acc0, computed as n = (u − hi(acc0)) · 2^32 +
    (bump_center − lo(acc0)); when |u − hi(acc0)| > ``bump_limit`` (2^30) the
    quotient exceeds z's range (|n| ≥ 2^62 > 2^31 |K_z|) and z saturates without the
    division, which keeps n inside int64.
    """

    error_of: int
    dz_mul: int
    dz_shift: int
    dz_rnd: int
    error: InputFormat
    bump_center: int
    bump_limit: int


@dataclass(frozen=True)
class FixedPointPlan:
    """Everything the generator and the bit-exact model need.

    See :mod:`tpgen.codegen.fixedpoint` for the arithmetic: gains ``G`` in
    Q(acc_frac − f_j) (``gain_frac``), differences ``E`` in Q(acc_frac + 2 − f_j)
    (``diff_frac``), blended per sample into K_j = G_j + Σ_{r in blend[j]} hi(w_r E_rj)
    (Q(acc_frac − f_j)); u = Σ_{j in law_terms} K_j x_j; rounding constant ``rnd32``.
    ``block`` is the one constant block of the step (the C array ``<name>_k``): the
    words ``G_at``/``E_at`` (−1: not stored, the value is 0), each table's position
    constants and rows; ``block_notes`` says what each word is. ``inputs`` are the
    formats of the words the caller passes (x[], with integral action z last; the
    reference in the format of ``inputs[integral.error_of]``); the law reads
    :attr:`law_inputs`.
    """

    name: str
    nx: int
    n_vertices: int
    sched: tuple[int, ...]           # per TP parameter, the index of its scheduling state
    dims: tuple[int, ...]            # weights per TP parameter (I_1, ..., I_N)
    rounding: str
    overflow: str
    sample_time: float
    inputs: tuple[InputFormat, ...]
    output: OutputFormat
    acc_frac: int                    # F
    G: tuple[int, ...]               # nx ints, Q(F − f_j)
    E: tuple[tuple[int, ...], ...]   # (R−1) × nx ints, Q(F + 2 − f_j)
    law_terms: tuple[int, ...]       # states j of the sum (K_j not identically 0)
    blend: tuple[tuple[int, ...], ...]   # per state j, the vertices r with E_rj != 0
    gain_frac: tuple[int, ...]
    diff_frac: tuple[int, ...]
    rnd32: int
    luts: tuple[WeightTable, ...]    # one weight table per TP parameter
    block: tuple[int, ...] = ()
    block_notes: tuple[str, ...] = ()
    G_at: tuple[int, ...] = ()
    E_at: tuple[tuple[int, ...], ...] = ()
    weight_tol: float = 0.0
    vertex_index: tuple[tuple[int, ...], ...] = ()   # (i_1..i_N) of each flat vertex
    u_max: float = 0.0
    bounds: Bounds | None = None
    du_bound: float = 0.0
    float_gains: tuple[tuple[float, ...], ...] = ()  # K_r (for the host target)
    integral: IntegralFormat | None = None   # integral action: z is the last input

    @property
    def n_measured(self) -> int:
        """The measured state inputs x[] (the law's inputs but the integrator)."""
        return self.nx - (1 if self.integral is not None else 0)

    @property
    def law_inputs(self) -> tuple[InputFormat, ...]:
        """The formats of the law's inputs: ``inputs``, with integral action the
        tracking error's own format (:attr:`IntegralFormat.error`) in place of the
        measured state it is formed from (``inputs`` keep the measured words' formats:
        x[] and r[])."""
        if self.integral is None:
            return self.inputs
        j = self.integral.error_of
        return self.inputs[:j] + (self.integral.error,) + self.inputs[j + 1:]

    @property
    def lut(self) -> WeightTable:
        """The table of the first (for the servo: the only) scheduling parameter."""
        return self.luts[0]

    def lut_summary(self) -> dict:
        """``{points, bytes, max_weight_error, weight_tol, block_bytes}`` over all tables
        (points: table rows; block_bytes: the whole constant block, gains included)."""
        return {"points": sum(t.entries for t in self.luts),
                "bytes": sum(t.bytes for t in self.luts),
                "max_weight_error": max((t.max_weight_error for t in self.luts),
                                        default=0.0),
                "weight_tol": self.weight_tol, "block_bytes": 4 * len(self.block)}

    def to_dict(self) -> dict:
        """The JSON form (lists, dicts, numbers, and ``format``: :data:`PLAN_FORMAT`):
        the manifest's ``plan``."""
        d = {"format": PLAN_FORMAT}
        d.update((f.name, getattr(self, f.name)) for f in dataclasses.fields(self))
        d["inputs"] = [asdict(i) for i in self.inputs]
        d["output"] = asdict(self.output)
        d["luts"] = [t.to_dict() for t in self.luts]
        d["bounds"] = {} if self.bounds is None else asdict(self.bounds)
        if self.integral is None:
            del d["integral"]                # regulation plans: as before integral action
        else:
            d["integral"] = asdict(self.integral)
        return _plain(d)

    @classmethod
    def from_dict(cls, d: dict, *, where: str = "plan") -> FixedPointPlan:
        """The plan of :meth:`to_dict` (a manifest's ``plan``).

        Parameters
        ----------
        d : dict
            The serialised plan.
        where : str
            What to name in an error (the manifest's path).

        Raises
        ------
        FormatVersionError
            ``d`` is of another :data:`PLAN_FORMAT` (key ``where``).
        PlanFormatError
            A field is missing, unknown or of the wrong kind.
        """
        if isinstance(d, dict) and d.get("format") != PLAN_FORMAT:
            raise FormatVersionError(where, "plan", d.get("format"), PLAN_FORMAT,
                                     "emit the module again")
        try:
            if not isinstance(d, dict):
                raise TypeError("the plan must be an object")
            kw = {k: _tuples(v) for k, v in d.items() if k != "format"}
            kw["inputs"] = tuple(InputFormat(**i) for i in d["inputs"])
            kw["output"] = OutputFormat(**d["output"])
            kw["luts"] = tuple(_table(t) for t in d["luts"])
            kw["bounds"] = Bounds(**_tuples(d["bounds"])) if d.get("bounds") else None
            kw["integral"] = _integral(d["integral"]) if d.get("integral") else None
            return cls(**kw)
        except (KeyError, TypeError, AttributeError) as exc:
            raise PlanFormatError(f"{type(exc).__name__}: {exc}") from None


def _integral(g: dict) -> IntegralFormat:
    kw = dict(g)
    kw["error"] = InputFormat(**g["error"])
    return IntegralFormat(**kw)


def _table(t: dict) -> WeightTable:
    kw = _tuples(t)
    kw["sides"] = tuple(TableSide(**s) for s in t.get("sides", ()))
    return WeightTable(**kw)


def _tuples(v: Any) -> Any:
    """JSON lists → tuples, recursively (dict values too)."""
    if isinstance(v, list):
        return tuple(_tuples(x) for x in v)
    if isinstance(v, dict):
        return {k: _tuples(x) for k, x in v.items()}
    return v


def _plain(v: Any) -> Any:
    """Tuples → lists, recursively: the JSON form."""
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v
