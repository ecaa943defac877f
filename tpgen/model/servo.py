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

from dataclasses import dataclass
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike

from .friction import Friction, equivalent_viscosity

__all__ = ["Motor", "Servo", "STATE_NAMES", "STATE_UNITS", "SCHED", "servo_matrices",
           "servo_lpv"]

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

