"""Design stage: the frozen closed loop of the *plant* (not of the TP model) under the
controller's own blended gains.

Everything else the design stage checks is about the TP model: the vertex loops, the
blend of the model's weights, the certificate on the polytope. The plant is the servo's
own LPV form A(ω), B (:func:`tpgen.model.servo.servo_matrices`), and the controller
blends its gains with *its* weights (the model's, interpolated; in an emitted module
the weight table's, quantised). Where the TP model misses the plant (an even uniform
grid skips ω = 0, where the equivalent viscosity peaks) the loop can be unstable for the
plant while every vertex loop is stable: the published preset's A(0) − B K(0) has
eigenvalues near +252 and +2.26 1/s, and its C loop limit-cycles.

:func:`plant_loop_check` evaluates, at the points of
a uniform and a refined grid (:func:`tpgen.tp.transform.refined_grid`: dense where
p(ω) changes fast), the located extrema of p(ω) (:func:`tpgen.tp.inclusion.inclusion_points`),
the equilibrium ω = 0 and the model's own grid,

.. math:: \\max \\operatorname{Re}\\,\\lambda\\big(A(ω) - B K(ω)\\big), \\qquad
          \\max \\big|\\lambda\\big(Φ(ω) - Γ(ω) K(ω)\\big)\\big|

with Φ, Γ the zero-order hold of (A(ω), B) at the sample time. With integral action the
state is (e, ω, i, z): ż = e continuous, and z_{k+1} = z_k + T_s e_k sampled (the
generated C's forward Euler). Frozen-parameter stability is necessary, not sufficient,
for the time-varying loop; the certificate (:mod:`tpgen.control.certify`) is the
sufficient part, valid for the plant where :func:`tpgen.tp.inclusion.polytope_inclusion`
holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.linalg import expm

from .design import Designed
from ..model.servo import SCHED, servo_lpv, servo_matrices
from ..errors import TransformError
from ..tp.transform import refined_grid
from ..tp.inclusion import DENSE_1D, Inclusion, inclusion_points, polytope_inclusion

__all__ = ["PlantCheck", "plant_loop_check", "model_gains", "UNSAFE_FLAG"]

#: Points of the loop check, uniform and again refined (:func:`refined_grid`), besides
#: the model's grid, the located extrema of p(ω) and ω = 0.
LOOP_POINTS = 1001
#: The emit flag that writes a module whose plant loop is unstable anyway.
UNSAFE_FLAG = "--unsafe-unstable-plant"


@dataclass
class PlantCheck:
    """The frozen plant loop over the domain, and the polytope's inclusion of the plant.

    Attributes
    ----------
    continuous_max_real, continuous_at : float
        Largest Re λ(A(ω) − B K(ω)) [1/s] and its ω [rad/s].
    sampled_max_abs, sampled_at : float
        Largest |λ| of the sampled loop and its ω.
    equilibrium : dict
        Both figures at ω = 0 (``None`` when 0 is outside the domain).
    points : int
        Velocities checked (where p(ω) is finite: the exact sign's ω = 0 is not).
    gains : str
        ``"table"`` (an emitted module's quantised weights) or ``"interpolated"``.
    inclusion : Inclusion
    """

    continuous_max_real: float
    continuous_at: float
    sampled_max_abs: float
    sampled_at: float
    equilibrium: dict | None
    points: int
    gains: str
    inclusion: Inclusion

    @property
    def stable(self) -> bool:
        return self.continuous_max_real < 0.0 and self.sampled_max_abs < 1.0

    def to_dict(self) -> dict:
        return {"stable": self.stable, "gains": self.gains, "points": self.points,
                "continuous": {"max_real_eig": self.continuous_max_real,
                               "at": self.continuous_at},
                "sampled": {"max_abs_eig": self.sampled_max_abs, "at": self.sampled_at},
                "equilibrium": self.equilibrium, "inclusion": self.inclusion.to_dict()}


def model_gains(d: Designed) -> Callable[[np.ndarray], np.ndarray]:
    """K(ω) (M, k) of the designed controller with the model's interpolated weights."""
    def K(w):
        W = d.model.weights_batch(np.asarray(w, dtype=float)[:, None])[0]   # (M, I)
        return np.einsum("mr,rk->mk", W, d.ctrl.gains[:, 0, :])
    return K


def _loops(d: Designed, w: np.ndarray, K: np.ndarray, Ts: float):
    """Continuous and sampled closed-loop matrices (M, n, n) of the plant at ω = w."""
    A, B = servo_matrices(d.cfg.servo, w)
    M, k = A.shape[0], A.shape[-1]
    Z = np.zeros((M, k + 1, k + 1))
    Z[:, :k, :k] = A * Ts
    Z[:, :k, k] = B[:, 0] * Ts
    E = expm(Z)
    Phi, Gam = E[:, :k, :k], E[:, :k, k:]
    if not d.ctrl.integral:
        return A - B[None] @ K[:, None, :], Phi - Gam @ K[:, None, :]
    n = k + 1                                   # (e, ω, i, z): e = θ − θ_ref
    Hc = np.zeros((M, n, n))
    Hc[:, :k, :k] = A
    Hc[:, k, 0] = 1.0                           # ż = e
    Hc -= np.concatenate([B, [[0.0]]])[None] @ K[:, None, :]
    Hd = np.zeros((M, n, n))
    Hd[:, :k, :k] = Phi
    Hd[:, k, 0] = Ts                            # z⁺ = z + Ts e (forward Euler, as the C)
    Hd[:, k, k] = 1.0
    Hd[:, :k, :] -= Gam @ K[:, None, :]
    return Hc, Hd


def plant_loop_check(d: Designed, gains: Callable[[np.ndarray], np.ndarray] | None = None,
                     *, label: str = "interpolated") -> PlantCheck:
    """The frozen plant loop and the polytope inclusion of a designed servo.

    Parameters
    ----------
    d : Designed
    gains : callable, optional
        ``gains(w) -> K`` (M, k) for velocities w (M,): the controller's blended gain.
        Default: :func:`model_gains` (the model's interpolated weights); an emitted
        module passes its table's (:func:`tpgen.codegen.bitexact.quantised_gains`).
    label : str
        Names the gains in the record (``"table"`` for an emitted module's).

    Returns
    -------
    PlantCheck
    """
    if len(SCHED) != 1 or d.model.n_params != 1:
        raise ValueError("plant_loop_check: the servo has one scheduling parameter")
    S = servo_lpv(d.cfg.servo)
    grid = np.asarray(d.model.grid[0], dtype=float)
    # the extrema of p(ω) are located once: the inclusion's points are the dense ones,
    # then the extrema and ω = 0 (inclusion_points), then the grid
    P = inclusion_points(S, d.model.domain, extra=grid[:, None])
    inc = polytope_inclusion(S, d.model.vertices, d.model.domain, points=P)
    a, b = d.model.domain[0]
    try:                        # dense where p(ω) changes fast (not for an exact sign)
        dense = refined_grid(d.cfg.servo.p, a, b, LOOP_POINTS)
    except TransformError:
        dense = np.zeros(0)
    w = np.unique(np.concatenate([np.linspace(a, b, LOOP_POINTS), dense,
                                  P[DENSE_1D:, 0]]))
    with np.errstate(all="ignore"):         # the exact sign: p(0) = −∞, no frozen loop
        w = w[np.isfinite(np.asarray(d.cfg.servo.p(w), dtype=float))]
    K = np.asarray((gains or model_gains(d))(w), dtype=float)
    Hc, Hd = _loops(d, w, K, d.cfg.control.sample_time)
    rc = np.linalg.eigvals(Hc).real.max(axis=1)
    rs = np.abs(np.linalg.eigvals(Hd)).max(axis=1)
    ic, is_ = int(np.argmax(rc)), int(np.argmax(rs))
    eq = None
    z = np.nonzero(w == 0.0)[0]
    if z.size:
        eq = {"continuous_max_real_eig": float(rc[z[0]]),
              "sampled_max_abs_eig": float(rs[z[0]])}
    return PlantCheck(continuous_max_real=float(rc[ic]), continuous_at=float(w[ic]),
                      sampled_max_abs=float(rs[is_]), sampled_at=float(w[is_]),
                      equilibrium=eq, points=int(w.size), gains=label, inclusion=inc)
