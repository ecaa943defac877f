"""Friction/servo model stage: static friction models as torque versus velocity.

The models of the paper's section 2, in SI units, vectorised over numpy arrays. Each
model gives the friction torque :math:`\\tau_f(\\omega)` that *opposes* motion
(:math:`\\tau_f(\\omega)\\,\\omega \\ge 0`; the paper's :math:`F_f = -\\tau_f`) and the
equivalent viscosity of eq. (17),

.. math:: p(\\omega) = -\\frac{\\tau_f(\\omega)}{J\\,\\omega},

with its limit at :math:`\\omega = 0` evaluated in closed form (never 0/0).
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["FRICTION_MODELS", "FrictionModel", "Friction", "magnitude_function", "folded_law",
           "scalar_friction", "friction_c", "smooth_sign", "friction_torque",
           "equivalent_viscosity"]


@dataclass(frozen=True)
class FrictionModel:
    """One friction law's entry in :data:`FRICTION_MODELS`: its parameters and its
    formula, written once.

    Every law has the form

    .. math:: \\tau_f(\\omega) = g(\\omega)\\,\\operatorname{sgn}(\\omega)
              \\;[+\\; F_v\\,\\omega],

    with the even magnitude g (:attr:`magnitude`) and the viscous term when
    :attr:`viscous` is set. :attr:`magnitude` is one expression in the common subset of
    Python and C: the parameter names, ``w`` (ω), literals, ``+ - * /`` with every
    operation parenthesised as MISRA C rule 12.1 asks, and the functions ``fabs``,
    ``exp`` and ``pow`` (the C library's, and in Python :mod:`math`'s or numpy's). The
    reference :func:`friction_torque`, the scalar :func:`scalar_law` of the Python
    plant and the C plant (``templates/plant.c.j2``, through
    :func:`friction_c`) are all made from it, so they cannot
    disagree on a formula.

    Attributes
    ----------
    required : tuple of str
        The :class:`Friction` parameters a config must give (besides ``sign`` and
        ``sign_gain``).
    optional : tuple of str
        The parameters it may give; an omitted one keeps :class:`Friction`'s default.
    magnitude : str or None
        g(ω), or None for a law without a sign term (``viscous``).
    viscous : bool
        Whether the law adds F_v ω.
    """

    required: tuple[str, ...]
    optional: tuple[str, ...]
    magnitude: str | None
    viscous: bool = False

    @property
    def params(self) -> tuple[str, ...]:
        """Every parameter the model uses: required, then optional."""
        return self.required + self.optional

    @property
    def formula(self) -> str:
        """τ_f(ω) as one line of text (``w`` for ω, ``sgn`` the exact or smooth sign),
        as the generated plant's header prints it."""
        terms = []
        if self.magnitude is not None:
            g = self.magnitude
            terms.append(f"{g} sgn(w)" if _is_atom(g) else f"({g}) sgn(w)")
        if self.viscous:
            terms.append("Fv w")
        return " + ".join(terms)


def _is_atom(expr: str) -> bool:
    return re.fullmatch(r"[A-Za-z_][A-Za-z_0-9]*", expr) is not None


#: The one table of the friction laws (eqs. 1-7 of the paper): per model its
#: parameters and its formula. Config validation, the reference
#: :func:`friction_torque`, the Python plant's :func:`scalar_law`, the C plant and the
#: tests read it; nothing else writes a friction formula.
FRICTION_MODELS: dict[str, FrictionModel] = {
    "coulomb": FrictionModel(("Fc",), ("Fs",), "Fc"),
    "viscous": FrictionModel(("Fv",), (), None, viscous=True),
    "coulomb-viscous": FrictionModel(("Fc", "Fv"), ("delta",),
                                     "Fc + (Fv * pow(fabs(w), delta))"),
    "stribeck-exp": FrictionModel(("Fc", "Fs", "Fv", "ws", "delta"), (),
                                  "Fc + ((Fs - Fc) * exp(-pow(fabs(w / ws), delta)))",
                                  viscous=True),
    "stribeck-lorentz": FrictionModel(("Fc", "Fs", "Fv", "ws"), (),
                                      "Fc + ((Fs - Fc) / (1.0 + ((w / ws) * (w / ws))))",
                                      viscous=True),
}

_MATH = {"fabs": math.fabs, "exp": math.exp, "pow": math.pow}
_NUMPY = {"fabs": np.abs, "exp": np.exp, "pow": np.power}


def magnitude_function(fr: "Friction", *, scalar: bool = False) -> Callable | None:
    """g(ω) of :attr:`FrictionModel.magnitude` as a function, with fr's parameters.

    Parameters
    ----------
    fr : Friction
    scalar : bool
        True: a function of one Python float built on :mod:`math` (the operations of
        the C plant, one by one); False: a numpy function of an array.

    Returns
    -------
    g : callable or None
        None for a law without a sign term.

    Examples
    --------
    >>> g = magnitude_function(Friction("stribeck-lorentz", Fc=0.1, Fs=0.3, ws=2.0))
    >>> [round(float(v), 6) for v in g(np.array([0.0, 2.0]))]
    [0.3, 0.2]
    """
    spec = FRICTION_MODELS[fr.model]
    if spec.magnitude is None:
        return None
    names = {k: float(getattr(fr, k)) for k in spec.params}
    namespace = {**(_MATH if scalar else _NUMPY), **names, "__builtins__": {}}
    return eval(_magnitude_code(fr.model), namespace)


def folded_law(model: str, functions: dict | None = None) -> Callable[..., np.ndarray]:
    """The law folded onto ω > 0 with the exact sign, its parameters free:
    ``h(w, **params) = g(w) [+ Fv w]``, for a fit that varies the parameters
    (:mod:`tpgen.model.identify`).

    Parameters
    ----------
    model : str
        One of :data:`FRICTION_MODELS`.
    functions : dict, optional
        ``fabs``, ``exp`` and ``pow`` to evaluate it with (default numpy's; a fit's
        complex-step Jacobian passes analytic ones).

    Examples
    --------
    >>> h = folded_law("coulomb-viscous")
    >>> float(h(np.array(2.0), Fc=0.1, Fv=0.05, delta=1.0))
    0.2
    """
    spec = FRICTION_MODELS[model]
    body = "0.0" if spec.magnitude is None else spec.magnitude
    if spec.viscous:
        body = f"({body}) + (Fv * w)"
    code = compile(f"lambda w, {', '.join(spec.params)}: {body}", f"<friction {model}>",
                   "eval")
    return eval(code, {**(_NUMPY if functions is None else functions), "__builtins__": {}})


@functools.lru_cache(maxsize=None)
def _magnitude_code(model: str):
    """The compiled ``lambda w: g`` of a model (compiled once per process)."""
    return compile(f"lambda w: {FRICTION_MODELS[model].magnitude}", f"<friction {model}>",
                   "eval")


def friction_c(model: str, prefix: str = "p->") -> list[str]:
    """The C statements after the sign ``s`` of the plant's friction function: the
    law of :data:`FRICTION_MODELS` written once, its parameters
    read through ``prefix`` (``p->Fc``); a parameter or the sign the law does not use
    is cast to void (MISRA C rule 2.7's intent, and no unused-variable warning).

    Examples
    --------
    >>> friction_c("stribeck-lorentz")[-1]
    'return ((p->Fc + ((p->Fs - p->Fc) / (1.0 + ((w / p->ws) * (w / p->ws))))) * s) + (p->Fv * w);'
    >>> friction_c("viscous")
    ['(void)s;', 'return p->Fv * w;']
    """
    spec = FRICTION_MODELS[model]
    names = "|".join(spec.params)

    def c(expr: str) -> str:
        return re.sub(rf"\b({names})\b", lambda m: prefix + m.group(1), expr)

    terms = []
    if spec.magnitude is not None:
        g = c(spec.magnitude)
        terms.append(f"{g} * s" if g == prefix + spec.magnitude else f"({g}) * s")
    if spec.viscous:
        terms.append(f"{prefix}Fv * w")
    body = terms[0] if len(terms) == 1 else " + ".join(f"({t})" for t in terms)
    unused = [f"(void){prefix}{k};" for k in spec.params
              if k != "Fv" and not re.search(rf"\b{k}\b", spec.magnitude or "")]
    if spec.magnitude is None:
        unused.append("(void)s;")
    return unused + [f"return {body};"]


# Below this |k w / 2| the series of tanh(x)/x is used: its first dropped term is
# 2x^4/15 < 1e-17 relative, so the series is exact in double precision.
_SERIES_X = 1e-4


@dataclass(frozen=True)
class Friction:
    """Parameters of one friction model (SI units: N·m, N·m·s/rad, rad/s).

    Parameters
    ----------
    model : str
        One of :data:`FRICTION_MODELS`.
    Fc : float
        Coulomb friction torque [N·m].
    Fs : float
        Static (break-away) friction torque [N·m], ``Fs >= Fc`` for Stribeck models.
    Fv : float
        Viscous coefficient [N·m·s/rad].
    ws : float
        Stribeck velocity [rad/s].
    delta : float
        Stribeck exponent δ (``stribeck-exp``) or viscous power δᵥ (``coulomb-viscous``).
    sign_gain : float or None
        ``k`` of the smooth sign of eq. (15), ``sgn(ω) ≈ 2/(1+e^(−kω)) − 1 = tanh(kω/2)``;
        ``None`` selects the exact (discontinuous) sign.
    """

    model: str
    Fc: float = 0.0
    Fs: float = 0.0
    Fv: float = 0.0
    ws: float = 1.0
    delta: float = 1.0
    sign_gain: float | None = 500.0
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self):
        if self.model not in FRICTION_MODELS:
            raise ValueError(f"model: unknown friction model {self.model!r}; expected one "
                             f"of {', '.join(FRICTION_MODELS)}")


def smooth_sign(w: ArrayLike, k: float | None = 500.0) -> np.ndarray | float:
    """Sign of velocity, exact or smooth.

    Notes
    -----
    The smooth sign of eq. (15), :math:`2/(1+e^{-k\\omega}) - 1`, equals
    :math:`\\tanh(k\\omega/2)` exactly and is evaluated that way: the exponential form
    overflows for :math:`\\omega < -1.42` rad/s at ``k = 500``. ``k=None`` gives ``sign``.
    """
    w = np.asarray(w, dtype=float)
    if k is None:
        return np.sign(w)
    return np.tanh(0.5 * k * w)


def _sign_over_w(w, k: float | None):
    """sgn(ω)/ω with its limit k/2 at ω = 0 (smooth sign) or +inf (exact sign)."""
    w = np.asarray(w, dtype=float)
    if k is None:
        aw = np.abs(w)
        safe = np.where(aw > 0.0, aw, 1.0)
        return np.where(aw > 0.0, 1.0 / safe, np.inf)
    h = 0.5 * k
    x = h * w
    small = np.abs(x) < _SERIES_X
    safe = np.where(small, 1.0, w)
    # tanh(x)/x = 1 - x^2/3 + 2x^4/15 - ...
    return np.where(small, h * (1.0 - x * x / 3.0), np.tanh(x) / safe)


def _power_over_w(w, delta: float):
    """|ω|^δ sgn(ω)/ω = |ω|^(δ−1), with its limit at ω = 0 (0, 1 or +inf)."""
    aw = np.abs(np.asarray(w, dtype=float))
    if delta == 1.0:
        return np.ones_like(aw)
    limit = 0.0 if delta > 1.0 else np.inf
    safe = np.where(aw > 0.0, aw, 1.0)
    return np.where(aw > 0.0, safe ** (delta - 1.0), limit)


def friction_torque(fr: Friction, w: ArrayLike,
                    applied: ArrayLike | None = None) -> np.ndarray | float:
    """Friction torque opposing motion, :math:`\\tau_f(\\omega)` [N·m].

    Parameters
    ----------
    fr : Friction
    w : array_like
        Velocity ω [rad/s].
    applied : array_like, optional
        Only for ``coulomb`` with the exact sign: the applied torque at rest. At ω = 0 the
        static friction balances it up to ``Fs`` (eq. 3): τ_f = clip(applied, −Fs, Fs).

    Notes
    -----
    ===================  =====================================================
    coulomb (1–3)        τ = Fc sgn(ω);  at ω = 0: |τ| ≤ Fs balances the load
    viscous (4)          τ = Fv ω
    coulomb-viscous (5)  τ = Fc sgn(ω) + Fv |ω|^δ sgn(ω)
    stribeck-exp (6)     τ = (Fc + (Fs − Fc) e^(−|ω/ωs|^δ)) sgn(ω) + Fv ω
    stribeck-lorentz (7) τ = (Fc + (Fs − Fc)/(1 + (ω/ωs)²)) sgn(ω) + Fv ω
    ===================  =====================================================

    (:data:`FRICTION_MODELS` holds the same formulas as text.) sgn is
    :func:`smooth_sign`; both signs are 0 at ω = 0, so every model gives τ = 0 there,
    except ``coulomb`` with the exact sign and ``applied``. This is the reference of
    the plant's friction: :func:`tpgen.control.simulate.scalar_friction` and the C plant
    compute the same formulas (without ``applied``).
    """
    w = np.asarray(w, dtype=float)
    s = smooth_sign(w, fr.sign_gain)
    spec = FRICTION_MODELS[fr.model]
    g = magnitude_function(fr)
    tau = 0.0 if g is None else g(w) * s
    if spec.viscous:
        tau = tau + fr.Fv * w
    if fr.model == "coulomb" and applied is not None and fr.sign_gain is None:
        tau = np.where(w == 0.0, np.clip(applied, -fr.Fs, fr.Fs), tau)
    return tau


def scalar_friction(fr: Friction) -> Callable[[float], float]:
    """The friction torque τ_f(ω) as a closure on one Python float.

    The fast path of :func:`friction_torque` (the reference) for the inner loop of the
    Python RK4 plant: the same :attr:`FrictionModel.magnitude` on :mod:`math`, in the
    operation order of the C plant (``templates/plant.c.j2``), so that the two plants
    agree bit for bit.

    Parameters
    ----------
    fr : Friction

    Returns
    -------
    tau : callable
        ``tau(w) -> float`` [N·m].

    Notes
    -----
    sgn(ω) = tanh(kω/2) (smooth) or the exact sign, 0 at ω = 0 (as the reference and
    the C plant; the static friction at rest that ``friction_torque(..., applied=...)``
    models for ``coulomb`` is not part of the plant). ``tests/test_law.py`` compares it
    with the reference for every model and both signs.

    Examples
    --------
    >>> tau = scalar_friction(Friction("coulomb-viscous", Fc=0.2, Fv=0.01, sign_gain=None))
    >>> tau(-3.0), tau(0.0)
    (-0.23, 0.0)
    """
    g = magnitude_function(fr, scalar=True)
    k2 = None if fr.sign_gain is None else 0.5 * fr.sign_gain
    Fv, tanh = fr.Fv, math.tanh

    def sgn(w):
        if k2 is not None:
            return tanh(k2 * w)
        return 1.0 if w > 0.0 else (-1.0 if w < 0.0 else 0.0)     # as the C plant

    if not FRICTION_MODELS[fr.model].viscous:
        return lambda w: g(w) * sgn(w)
    if g is None:
        return lambda w: Fv * w
    return lambda w: (g(w) * sgn(w)) + (Fv * w)


def equivalent_viscosity(fr: Friction, J: float, w: ArrayLike) -> np.ndarray | float:
    """Equivalent viscosity :math:`p(\\omega) = -\\tau_f(\\omega)/(J\\omega)` [1/s] (eq. 17).

    Notes
    -----
    Evaluated as a sum of closed-form ratios, so ω = 0 gives the exact limit: with the
    smooth sign :math:`\\tanh(k\\omega/2)/\\omega \\to k/2`, e.g. for the Stribeck models
    :math:`p(0) = -(F_v + (k/2) F_s)/J`. With the exact sign (or a viscous power δ < 1)
    the limit is :math:`-\\infty` and that is what is returned, without a warning.
    """
    w = np.asarray(w, dtype=float)
    so = _sign_over_w(w, fr.sign_gain)
    spec = FRICTION_MODELS[fr.model]
    num = np.full_like(w, fr.Fv) if spec.viscous else np.zeros_like(w)
    with np.errstate(invalid="ignore"):  # 0 * inf when Fc == 0 with the exact sign
        if fr.model == "coulomb-viscous":
            # g sgn(w)/w with g = Fc + Fv |w|^d: the viscous part's exact-sign limit at
            # w = 0 is 0, Fv or inf for d >, =, < 1 (|w|^(d-1)), not Fv |w|^d * inf
            if fr.sign_gain is None:
                visc = _times(fr.Fv, _power_over_w(w, fr.delta))
            else:
                visc = _times(fr.Fv, np.abs(w) ** fr.delta * so)
            num = _times(fr.Fc, so) + visc
        elif spec.magnitude is not None:
            num = num + _times(magnitude_function(fr)(w), so)
    return -num / J


def _times(c, a):
    """c * a with 0 * inf := 0 (a zero coefficient removes the term)."""
    a = np.asarray(a, dtype=float)
    c = np.asarray(c, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.where(c == 0.0, 0.0, c * a)
