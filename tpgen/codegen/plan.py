"""Fixed-point plan stage: the typed plan — what the generator and the bit-exact model read.

:func:`tpgen.codegen.fixedpoint.plan_controller` builds a :class:`FixedPointPlan` once;
the templates render from its serialised form (:meth:`FixedPointPlan.to_dict`, the
``plan`` of ``manifest.json``, as acados renders from its JSON) and
:mod:`tpgen.codegen.bitexact` computes from the same object, so the two cannot drift
apart. :meth:`FixedPointPlan.from_dict` is the inverse (a manifest's ``plan``); it
raises :class:`PlanFormatError` on a malformed one.

Every number is an integer word or shift unless its name says otherwise; Q(f) means
value = word · 2^−f. All dataclasses are frozen and hold tuples: a plan is never
changed after it is built.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["Format", "InputFormat", "OutputFormat", "Segment", "WeightTable", "Bounds",
           "IntegralFormat",
           "FixedPointPlan", "PlanFormatError"]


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
class Segment:
    """One uniformly spaced segment of a weight table.

    For a (folded, centred) scheduling word a ≥ start_q the table position is
    ``pos = ((a · mul) >> 32) + base`` in Q(k) row units; ``offset`` is the segment's
    first row, ``count`` its breakpoints; ``start``/``spacing`` in physical units.
    """

    start_q: int
    mul: int
    base: int
    offset: int
    count: int
    start: float
    spacing: float
    inv_spacing: float


@dataclass(frozen=True)
class WeightTable:
    """The weight table of one scheduling parameter (weights in Q30).

    ``table`` has ``rows`` rows (the last a sentinel copy) of ``cols`` = I − 1 weights;
    the I-th weight is ONE minus the others. A parameter with one weight has no
    segments (``is_constant``): its weight is ONE everywhere.
    ``frac_shift`` = 32 − k turns the Q(k) position's fraction into Q32;
    ``clamp_end``: words beyond ``end_q`` are clamped to it.

    ``max_weight_error`` is max |table − TP weight| over the reachable input words,
    measured bit-exactly at every knot of the two piecewise-linear functions (TP grid
    points, breakpoints) and ±3 LSB around it: exact up to rounding. Between knots the
    error exceeds it by at most ``rounding_slack`` (input LSB × slope, the truncated row
    position, the interpolation rounding), which ``du_bound`` adds.
    """

    suffix: str
    entries: int = 0
    bytes: int = 0
    max_weight_error: float = 0.0
    segments: tuple[Segment, ...] = ()
    folded: bool = False
    center_q: int = 0
    end_q: int = 0
    k: int = 0
    frac_shift: int = 32
    center: float = 0.0
    float_table: tuple[tuple[float, ...], ...] = ()
    size: int = 0
    clamp_end: bool = False
    table: tuple[tuple[int, ...], ...] = ()
    rows: int = 0
    cols: int = 0
    n_weights: int = 1
    weight_frac: int = 30
    grid: tuple[float, ...] = ()
    rounding_slack: float = 0.0

    @property
    def is_constant(self) -> bool:
        return not self.segments

    def to_dict(self) -> dict:
        """JSON form; a constant table keeps only what describes it."""
        if self.is_constant:
            return {"entries": 0, "bytes": 0, "max_weight_error": 0.0, "segments": [],
                    "suffix": self.suffix}
        return _plain(asdict(self))


@dataclass(frozen=True)
class Bounds:
    """Interval bounds (absolute values, in LSB) of every intermediate over all
    saturated input words (:func:`tpgen.codegen.fixedpoint.prove`)."""

    input_words: tuple[int, ...]
    b_acc: tuple[int, ...]
    b: tuple[int, ...]
    u_acc: int
    u_pre_sat: int
    int64_limit: int
    table_step: tuple[int, ...]


@dataclass(frozen=True)
class IntegralFormat:
    """The integrator of the tracking error of measured state ``error_of`` (integral
    action). The law's last input is the integrator z; per sample, with
    e = sat31(x[error_of] − r) (int64 difference, in the state's format),

        z ← sat31(z + ((e · dz_mul + dz_rnd) >> dz_shift))   when u was not saturated

    so that z ≈ Σ Ts·e in Q(z's frac_bits): dz_mul · 2^−dz_shift = Ts · 2^(f_z − f_e),
    dz_mul in [2^30, 2^31). |e · dz_mul| < 2^61 and |z + dz| < 2^62: int64 throughout.
    """

    error_of: int
    dz_mul: int
    dz_shift: int
    dz_rnd: int


@dataclass(frozen=True)
class FixedPointPlan:
    """Everything the generator and the bit-exact model need.

    See :mod:`tpgen.codegen.fixedpoint` for the arithmetic: gains ``G`` in
    Q(acc_frac − f_j) (``gain_frac``), differences ``E`` in Q(acc_frac + 2 − f_j)
    (``diff_frac``), b_r in Q(b_frac), rounding constants ``rnd32``/``rnd31``.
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
    b_frac: int                      # F − 30
    G: tuple[int, ...]               # nx ints, Q(F − f_j)
    G_terms: tuple[int, ...]         # indices j with G_j != 0 (the C code skips zeros)
    E_terms: tuple[tuple[int, ...], ...]   # per r, indices j with E_rj != 0
    E: tuple[tuple[int, ...], ...]   # (R−1) × nx ints, Q(F + 2 − f_j)
    gain_frac: tuple[int, ...]
    diff_frac: tuple[int, ...]
    rnd32: int
    rnd31: int
    luts: tuple[WeightTable, ...]    # one weight table per TP parameter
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
    def lut(self) -> WeightTable:
        """The table of the first (for the servo: the only) scheduling parameter."""
        return self.luts[0]

    def lut_summary(self) -> dict:
        """``{points, bytes, max_weight_error}`` over all tables."""
        return {"points": sum(t.entries for t in self.luts),
                "bytes": sum(t.bytes for t in self.luts),
                "max_weight_error": max((t.max_weight_error for t in self.luts),
                                        default=0.0)}

    def to_dict(self) -> dict:
        """The JSON form (lists, dicts, numbers): the manifest's ``plan``."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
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
    def from_dict(cls, d: dict) -> FixedPointPlan:
        """The plan of :meth:`to_dict` (a manifest's ``plan``).

        Raises
        ------
        PlanFormatError
            A field is missing, unknown or of the wrong kind.
        """
        try:
            if not isinstance(d, dict):
                raise TypeError("the plan must be an object")
            kw = {k: _tuples(v) for k, v in d.items()}
            kw["inputs"] = tuple(InputFormat(**i) for i in d["inputs"])
            kw["output"] = OutputFormat(**d["output"])
            kw["luts"] = tuple(_table(t) for t in d["luts"])
            kw["bounds"] = Bounds(**_tuples(d["bounds"])) if d.get("bounds") else None
            kw["integral"] = IntegralFormat(**d["integral"]) if d.get("integral") else None
            return cls(**kw)
        except (KeyError, TypeError, AttributeError) as exc:
            raise PlanFormatError(f"{type(exc).__name__}: {exc}") from None


def _table(t: dict) -> WeightTable:
    kw = _tuples(t)
    kw["segments"] = tuple(Segment(**s) for s in t.get("segments", ()))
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
