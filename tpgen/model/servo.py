"""Friction/servo model stage: the DC servo of section 4, its parameters and LPV system.

State x = (θ, ω, i) [rad, rad/s, A], input u [V]:

.. math::

    \\dot\\theta = \\omega,\\quad
    \\dot\\omega = -\\tau_f(\\omega)/J + (K_t/J)\\, i,\\quad
    \\dot i = -(K_e/L_a)\\,\\omega - (R_a/L_a)\\, i + u/L_a

and its LPV form (eq. 16) with the equivalent viscosity p(ω) = −τ_f(ω)/(Jω) (eq. 17):

.. math::

    A(\\omega) = \\begin{pmatrix}0&1&0\\\\0&p(\\omega)&K_t/J\\\\0&-K_e/L_a&-R_a/L_a\\end{pmatrix},
    \\quad B = (0, 0, 1/L_a)^T.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike

from ..errors import DesignError
from .friction import FRICTION_MODELS, Friction, equivalent_viscosity, magnitude_function

__all__ = ["Motor", "Servo", "STATE_NAMES", "STATE_UNITS", "SCHED", "servo_matrices",
           "servo_lpv", "stall_torque", "stall_current", "current_bound",
           "CURRENT_MARGIN", "check_breakaway", "friction_stiffness"]

#: The margin of the default current range over the largest current expected
#: (:func:`current_bound`).
CURRENT_MARGIN = 1.25

STATE_NAMES = ("theta", "omega", "current")
STATE_UNITS = ("rad", "rad/s", "A")
#: The scheduling map: TP parameter n of :func:`servo_lpv` is state ``SCHED[n]``
#: (the servo has one parameter, ω = state 1), so ``P = X[:, list(SCHED)]``.
SCHED = (1,)

@dataclass(frozen=True)
class Motor:
    """DC motor with its load, SI units.

    Parameters
    ----------
    J : float   inertia [kg·m²]
    Kt : float  torque constant [N·m/A]
    Ke : float  back-EMF constant [V·s/rad]
    Ra : float  armature resistance [Ω]
    La : float  armature inductance [H]
    """

    J: float
    Kt: float
    Ke: float
    Ra: float
    La: float


@dataclass(frozen=True)
class Servo:
    """A motor and its friction: everything the plant equations need."""

    motor: Motor
    friction: Friction

    def p(self, w: ArrayLike) -> np.ndarray | float:
        """Equivalent viscosity p(ω) [1/s] (eq. 17)."""
        return equivalent_viscosity(self.friction, self.motor.J, w)


def servo_matrices(servo: Servo, w: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """A(ω) and B of eq. (16).

    Parameters
    ----------
    w : array_like, shape (M,) or scalar

    Returns
    -------
    A : ndarray, shape (M, 3, 3) (or (3, 3) for scalar ω)
    B : ndarray, shape (3, 1)
    """
    m = servo.motor
    w = np.asarray(w, dtype=float)
    A = np.zeros(w.shape + (3, 3))
    A[..., 0, 1] = 1.0
    A[..., 1, 1] = servo.p(w)
    A[..., 1, 2] = m.Kt / m.J
    A[..., 2, 1] = -m.Ke / m.La
    A[..., 2, 2] = -m.Ra / m.La
    B = np.array([[0.0], [0.0], [1.0 / m.La]])
    return A, B


def servo_lpv(servo: Servo) -> Callable[[ArrayLike], np.ndarray]:
    """The system matrix S(ω) = [A(ω) B] (3 × 4) as a vectorised LPV callable.

    Returns
    -------
    S : callable
        ``S(P)`` with P of shape (M, 1) gives an array (M, 3, 4). It carries
        ``S.vectorized = True`` and ``S.depends`` (only element (1, 1) depends on ω), so
        the TP transform samples the one varying element only.
    """

    def S(P):
        P = np.asarray(P, dtype=float)
        A, B = servo_matrices(servo, P[:, 0])
        out = np.empty((P.shape[0], 3, 4))
        out[:, :, :3] = A
        out[:, :, 3] = B[:, 0]
        return out

    S.vectorized = True
    S.depends = {(1, 1): (0,)}
    return S



def stall_torque(motor: Motor, u_max: float) -> float:
    """The largest torque the motor gives at rest, :math:`K_t u_{max}/R_a` [N·m]
    (the whole supply across the winding, no back-EMF)."""
    return motor.Kt * float(u_max) / motor.Ra


def stall_current(motor: Motor, u_max: float) -> float:
    """The largest current at rest, :math:`u_{max}/R_a` [A]."""
    return float(u_max) / motor.Ra


def current_bound(motor: Motor, u_max: float, largest: float = 0.0) -> float:
    """The default bound of the current's range [A]: :data:`CURRENT_MARGIN` × the
    larger of the stall current and ``largest`` (e.g. twice a simulated |i|): the
    fixed-point plan's default and the ADC's default full scale."""
    return CURRENT_MARGIN * max(stall_current(motor, u_max), float(largest))


def check_breakaway(servo: Servo, u_max: float) -> None:
    """Refuse a servo that cannot break away: a friction torque at rest
    :math:`g(0)` (``Fs`` of the Stribeck laws, ``Fc`` of Coulomb's) not below
    :func:`stall_torque`. Such a motor never leaves rest whatever the controller does.

    Raises
    ------
    DesignError
        Naming ``friction.Fs`` (or ``friction.Fc``), with both torques.
    """
    fr = servo.friction
    g = magnitude_function(fr)
    if g is None:
        return
    at_rest = float(np.ravel(g(np.zeros(1)))[0])
    stall = stall_torque(servo.motor, u_max)
    if at_rest >= stall:
        key = "friction.Fs" if "Fs" in FRICTION_MODELS[fr.model].magnitude else "friction.Fc"
        raise DesignError(key, f"the friction at rest, {at_rest:.4g} N m, is not below the "
                          f"motor's stall torque Kt u_max / Ra = {stall:.4g} N m: the motor "
                          f"cannot break away; check the friction fit, motor.Kt, motor.Ra "
                          f"and control.u_max")


def friction_stiffness(servo: Servo, domain: tuple[float, float],
                       points: int = 2001) -> tuple[float, float, tuple[str, ...]]:
    """Where the equivalent viscosity is stiffest over ``domain``, and which
    ``[friction]`` keys make it so.

    Returns
    -------
    (p, w, keys)
        :math:`p(\\omega^*)` [1/s] of largest magnitude over ``points`` uniform
        velocities and ω = 0 (when in the domain), its :math:`\\omega^*`, and the keys
        of the larger of its two parts there: the sign part (``Fc``, ``Fs``,
        ``sign_gain``) or the viscous part (``Fv``, and ``delta`` of
        ``coulomb-viscous``).
    """
    lo, hi = domain
    w = np.linspace(lo, hi, points)
    if lo < 0.0 < hi:
        w = np.append(w, 0.0)
    fr, J = servo.friction, servo.motor.J
    p = np.asarray(equivalent_viscosity(fr, J, w))
    i = int(np.nanargmax(np.abs(np.where(np.isfinite(p), p, np.inf))))
    spec = FRICTION_MODELS[fr.model]
    sign_keys = tuple(k for k in ("Fc", "Fs") if k in spec.params)
    if fr.sign_gain is not None and sign_keys:
        sign_keys += ("sign_gain",)
    visc_keys = ("Fv", "delta") if fr.model == "coulomb-viscous" else \
        (("Fv",) if spec.viscous else ())
    sign_only = dataclasses.replace(fr, Fv=0.0)
    p_sign = abs(float(np.asarray(equivalent_viscosity(sign_only, J, w[i:i + 1]))[0]))
    p_all = abs(float(p[i]))
    keys = sign_keys if (p_sign >= p_all - p_sign or not visc_keys) else visc_keys
    return float(p[i]), float(w[i]), tuple(f"friction.{k}" for k in keys)
