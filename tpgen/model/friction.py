"""Friction/servo model stage: static friction models as torque versus velocity.

The models of the paper's section 2, in SI units, vectorised over numpy arrays. Each
model gives the friction torque :math:`\\tau_f(\\omega)` that *opposes* motion
(:math:`\\tau_f(\\omega)\\,\\omega \\ge 0`; the paper's :math:`F_f = -\\tau_f`) and the
equivalent viscosity of eq. (17),

.. math:: p(\\omega) = -\\frac{\\tau_f(\\omega)}{J\\,\\omega},

with its limit at :math:`\\omega = 0` evaluated in closed form (never 0/0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["FRICTION_MODELS", "FrictionModel", "Friction", "smooth_sign", "friction_torque",
           "equivalent_viscosity"]


@dataclass(frozen=True)
class FrictionModel:
    """One friction model's entry in :data:`FRICTION_MODELS`.

    Attributes
    ----------
    required : tuple of str
        The :class:`Friction` parameters a config must give (besides ``sign`` and
        ``sign_gain``).
    optional : tuple of str
        The parameters it may give; an omitted one keeps :class:`Friction`'s default.
    formula : str
        τ_f(ω) as plain text (``w`` for ω, ``sgn`` the exact or smooth sign), as the
        generated plant's header prints it.
    """

    required: tuple[str, ...]
    optional: tuple[str, ...]
    formula: str

    @property
    def params(self) -> tuple[str, ...]:
        """Every parameter the model uses: required, then optional."""
        return self.required + self.optional


#: The one table of the friction models: per model its parameters and its formula
#: (config validation, the generated plant's documentation and the tests read it).
#: :func:`friction_torque` computes these formulas, the scalar fast path
#: :func:`tpgen.control.simulate.scalar_friction` and the C plant (``templates/plant.c.j2``)
#: repeat them and are tested against it (``tests/test_law.py``).
FRICTION_MODELS: dict[str, FrictionModel] = {
    "coulomb": FrictionModel(("Fc",), ("Fs",), "Fc sgn(w)"),
    "viscous": FrictionModel(("Fv",), (), "Fv w"),
    "coulomb-viscous": FrictionModel(("Fc", "Fv"), ("delta",),
                                     "(Fc + Fv |w|^delta) sgn(w)"),
    "stribeck-exp": FrictionModel(("Fc", "Fs", "Fv", "ws", "delta"), (),
                                  "(Fc + (Fs - Fc) exp(-|w/ws|^delta)) sgn(w) + Fv w"),
    "stribeck-lorentz": FrictionModel(("Fc", "Fs", "Fv", "ws"), (),
                                      "(Fc + (Fs - Fc) / (1 + (w/ws)^2)) sgn(w) + Fv w"),
}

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


def _stribeck_shape(fr: Friction, w):
    """The Stribeck decay g(ω) in [0, 1], g(0) = 1 (eqs. 6 and 7)."""
    r = np.asarray(w, dtype=float) / fr.ws
    if fr.model == "stribeck-exp":
        return np.exp(-np.abs(r) ** fr.delta)
    return 1.0 / (1.0 + r * r)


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
    m = fr.model
    if m == "coulomb":
        tau = fr.Fc * s
        if applied is not None and fr.sign_gain is None:
            tau = np.where(w == 0.0, np.clip(applied, -fr.Fs, fr.Fs), tau)
        return tau
    if m == "viscous":
        return fr.Fv * w
    if m == "coulomb-viscous":
        return fr.Fc * s + fr.Fv * np.abs(w) ** fr.delta * s
    return (fr.Fc + (fr.Fs - fr.Fc) * _stribeck_shape(fr, w)) * s + fr.Fv * w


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
    m = fr.model
    with np.errstate(invalid="ignore"):  # 0 * inf when Fc == 0 with the exact sign
        if m == "coulomb":
            num = _times(fr.Fc, so)
        elif m == "viscous":
            num = np.full_like(w, fr.Fv)
        elif m == "coulomb-viscous":
            # Fv |w|^d sgn(w)/w: smooth sign -> Fv |w|^d (tanh(kw/2)/w), finite at 0;
            # exact sign -> Fv |w|^(d-1), limit 0, Fv or inf at 0 for d >, =, < 1.
            if fr.sign_gain is None:
                visc = _times(fr.Fv, _power_over_w(w, fr.delta))
            else:
                visc = _times(fr.Fv, np.abs(w) ** fr.delta * so)
            num = _times(fr.Fc, so) + visc
        else:
            num = _times(fr.Fc + (fr.Fs - fr.Fc) * _stribeck_shape(fr, w), so) + fr.Fv
    return -num / J


def _times(c, a):
    """c * a with 0 * inf := 0 (a zero coefficient removes the term)."""
    a = np.asarray(a, dtype=float)
    c = np.asarray(c, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.where(c == 0.0, 0.0, c * a)
