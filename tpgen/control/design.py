"""Design stage: one state feedback per vertex system and the blended TP control law.

For every vertex :math:`(A_r, B_r)` of the TP model a gain :math:`K_r` is placed so that
:math:`\\operatorname{eig}(A_r - B_r K_r)` equals the requested poles (eq. 20), or all
gains come from one LMI problem with a common Lyapunov function (:mod:`tpgen.control.lmi`); the
controller blends them with the model's weighting functions (paper, Case 3):

.. math:: u = -\\Big(\\sum_r w_r(p)\\, K_r\\Big) x, \\quad |u| \\le u_{max}.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from ..errors import DesignError, UncontrollableError
from .lmi import LMIDesign, LMISpec, flat_vertices, lmi_design, state_scaling
from ..model.config import Config, ControlConfig
from ..tp.transform import TPModel

if TYPE_CHECKING:                          # observer.py imports this module
    from .observer import ObserverGains

__all__ = ["TPController", "Designed", "integral_model", "linear_variant", "place", "design", "design_lmi", "lmi_spec", "blend_gain", "control_law",
           "control_law_batch"]


@dataclass
class TPController:
    """Per-vertex gains on a TP model's vertex grid.

    Attributes
    ----------
    gains : ndarray, shape (I_1, ..., I_N, m, k)
        K_r for every vertex, in the vertex array's index order.
    poles : ndarray
        The requested closed-loop poles (empty for an LMI design).
    closed_loop_poles : ndarray, shape (I_1, ..., I_N, k)
        eig(A_r − B_r K_r) of every vertex, sorted.
    u_max : float
    method : {"place", "lmi"}
    lmi : LMIDesign or None
        The verified LMI solution (X, decay rate, margins) of an LMI design.
    integral : bool
        The gains act on the state with an integrator of the position error,
        (e, ω, i, z) with e = θ − θ_ref and ż = e (:func:`integral_model`): k + 1 columns.
    """

    gains: np.ndarray
    poles: np.ndarray
    closed_loop_poles: np.ndarray
    u_max: float
    method: str = "place"
    lmi: LMIDesign | None = None
    integral: bool = False

    def to_dict(self) -> dict:
        """JSON-serialisable (complex numbers as [re, im]; the LMI solution is not kept)."""
        def cplx(a):
            a = np.asarray(a, dtype=complex)
            return {"shape": list(a.shape), "re": a.real.ravel().tolist(),
                    "im": a.imag.ravel().tolist()}
        d = {"gain_shape": list(self.gains.shape), "gains": self.gains.ravel().tolist(),
             "poles": cplx(self.poles), "closed_loop_poles": cplx(self.closed_loop_poles),
             "u_max": self.u_max, "method": self.method}
        if self.integral:
            d["integral"] = True
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TPController":
        def cplx(c):
            return (np.asarray(c["re"], dtype=float) + 1j * np.asarray(c["im"], dtype=float)
                    ).reshape(c["shape"])
        return cls(gains=np.asarray(d["gains"], dtype=float).reshape(d["gain_shape"]),
                   poles=cplx(d["poles"]), closed_loop_poles=cplx(d["closed_loop_poles"]),
                   u_max=float(d["u_max"]), method=d["method"],
                   integral=bool(d.get("integral", False)))


@dataclass
class Designed:
    """A config with its TP model and per-vertex controller.

    ``hulls`` (``tp.hull = "auto"``): per hull tried, ``{"hull", "feasible",
    "max_decay_rate", "capped"}``; the model is the one on the chosen hull.
    ``observer``: the TP observer's gains when ``[sensors]`` estimates a state
    (:func:`tpgen.control.observer.design_observer`), else None.
    """

    cfg: Config
    model: TPModel
    ctrl: TPController
    hulls: list = field(default_factory=list)
    observer: "ObserverGains | None" = None   # [sensors]: the TP observer's gains

    @property
    def design_model(self) -> TPModel:
        """The TP model the gains were designed on (and are certified on): the servo's,
        augmented by the integrator when the controller has integral action."""
        return integral_model(self.model) if self.ctrl.integral else self.model


def integral_model(model: TPModel) -> TPModel:
    """The TP model with an integrator of the tracking error of state 0 appended.

    With e = x_0 − r (a constant reference; the servo's dynamics do not depend on θ, so
    shifting it is exact) and ż = e, every vertex [A_r B_r] becomes

    .. math:: A_r^a = \\begin{bmatrix} A_r & 0 \\\\ e_1^\\top & 0 \\end{bmatrix},\\qquad
              B_r^a = \\begin{bmatrix} B_r \\\\ 0 \\end{bmatrix}

    on the same weighting functions, so the TP structure (and the LMI and certificate
    machinery) carries over unchanged.
    """
    V = model.vertices
    k = V.shape[-2]
    Va = np.zeros(V.shape[:-2] + (k + 1, V.shape[-1] + 1))
    Va[..., :k, :k] = V[..., :, :k]
    Va[..., :k, k + 1:] = V[..., :, k:]
    Va[..., k, 0] = 1.0
    return dataclasses.replace(model, vertices=Va)


def linear_variant(d: Designed) -> Designed:
    """The linear-feedback controller of the published LF cases: vertex 1 and K¹ only,
    as a one-vertex TP model (weight ≡ 1), named ``<name>_lf``."""
    m = d.model
    V1 = m.vertices.reshape((-1,) + m.vertices.shape[-2:])[:1]
    K1 = d.ctrl.gains.reshape((-1,) + d.ctrl.gains.shape[-2:])[:1]
    model = dataclasses.replace(m, vertices=V1, ranks=(1,),
                                grid_weights=[np.ones((len(m.grid[0]), 1))])
    ctrl = dataclasses.replace(d.ctrl, gains=K1, closed_loop_poles=d.ctrl.closed_loop_poles
                               .reshape(-1, d.ctrl.closed_loop_poles.shape[-1])[:1])
    raw = d.cfg.to_dict()
    raw["name"] = f"{d.cfg.name}_lf"[:31]
    cfg = dataclasses.replace(d.cfg, name=raw["name"], raw=raw)
    return Designed(cfg=cfg, model=model, ctrl=ctrl)


def _controllability_rank(A, B) -> int:
    """Rank by the PBH test: min over eigenvalues λ of rank [A − λI, B]."""
    k = A.shape[0]
    ranks = []
    scale = max(np.linalg.norm(A, 2), np.linalg.norm(B, 2), 1.0)
    for lam in np.linalg.eigvals(A):
        M = np.hstack([A - lam * np.eye(k), B])
        s = np.linalg.svd(M, compute_uv=False)
        ranks.append(int(np.sum(s > 1e-10 * scale)))
    return min(ranks) if ranks else k


def place(A: ArrayLike, B: ArrayLike, poles: ArrayLike, *,
          label: str = "system") -> np.ndarray:
    """State-feedback gain K with eig(A − BK) = poles.

    Parameters
    ----------
    A : (k, k) array_like
    B : (k, m) array_like
    poles : sequence of complex, length k
        Repeated poles are allowed up to multiplicity rank(B), and in any multiplicity
        for a single input.
    label : str
        Names the system in error messages (e.g. ``"vertex 2"``).

    Returns
    -------
    K : ndarray, shape (m, k)

    Raises
    ------
    DesignError
        The system is uncontrollable, the pole set is impossible (wrong length,
        unpaired complex poles, a multiplicity above rank(B)) or the placement misses.

    Notes
    -----
    A single input has one gain for any pole set (of any multiplicity): Ackermann's
    formula on the balanced system. Several inputs use :func:`scipy.signal.place_poles`
    (Kautsky–Nichols–Van Dooren / Tits–Yang). The result is verified.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    poles = np.asarray(poles, dtype=complex)
    k = A.shape[0]
    if A.shape != (k, k) or B.ndim != 2 or B.shape[0] != k:
        raise DesignError(label, f"A must be square and B have {k} rows, got A {A.shape}, "
                          f"B {B.shape}")
    if poles.shape != (k,):
        raise DesignError("poles", f"{label} has {k} states, got {poles.size} poles")
    rank = _controllability_rank(A, B)
    if rank < k:
        raise UncontrollableError(label, f"uncontrollable (controllable rank {rank} of {k})",
                                  A, B)
    if not np.allclose(np.sort_complex(poles), np.sort_complex(poles.conj())):
        raise DesignError("poles", "complex poles must come in conjugate pairs")
    mb = np.linalg.matrix_rank(B)
    vals, counts = np.unique(np.round(poles, 12), return_counts=True)
    mult = int(counts.max())
    if mult > mb and B.shape[1] > 1:
        raise DesignError("poles", f"pole {vals[counts.argmax()]} repeated "
                          f"{mult} times, more than rank(B) = {mb} allows")
    if B.shape[1] == 1:                    # single input: the unique gain (Ackermann)
        K = _ackermann(A, B, poles)
    else:
        from scipy.signal import place_poles     # 0.6 s to import: only for MIMO
        real = poles.real if np.all(poles.imag == 0) else poles
        try:
            res = place_poles(A, B, real, method="YT")
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise DesignError(label, f"pole placement failed: {exc}") from None
        K = np.asarray(res.gain_matrix, dtype=float)
    got = np.sort_complex(np.linalg.eigvals(A - B @ K))
    want = np.sort_complex(poles)
    # a pole of multiplicity q moves by ~ε^(1/q) under rounding ε
    tol = 1e-6 if mult == 1 else max(1e-4, 10 * np.finfo(float).eps ** (1.0 / mult))
    if not np.allclose(got, want, rtol=tol, atol=tol * max(1.0, np.abs(want).max())):
        raise DesignError(label, f"placed poles {got} miss the requested {want}")
    return K


def _ackermann(A, b, poles) -> np.ndarray:
    """K = e_nᵀ 𝒞⁻¹ φ(A) for a single input (any pole multiplicity).

    Computed on the balanced, time-normalised system x = D x̃, Ã = D⁻¹AD/s (D a power
    of two: exact), so the controllability matrix is well conditioned; K = K̃ D⁻¹.
    """
    k = A.shape[0]
    d, s = state_scaling(A[None])
    At = A * d[None, :] / d[:, None] / s
    bt = b[:, 0] / d / s
    ctrb = np.column_stack([np.linalg.matrix_power(At, j) @ bt for j in range(k)])
    coef = np.real_if_close(np.poly(poles / s)).real        # φ(λ) = Π (λ − p/s)
    phi = sum(c * np.linalg.matrix_power(At, k - j) for j, c in enumerate(coef))
    Kt = np.linalg.solve(ctrb.T, np.eye(k)[:, -1]) @ phi
    return (Kt / d)[None, :]


def design(model: TPModel, poles: ArrayLike, u_max: float, *,
           integral: bool = False) -> TPController:
    """Place ``poles`` on every vertex ``[A_r B_r]`` of a TP model of S = [A B].

    Parameters
    ----------
    model : TPModel
        Vertices of shape (I_1, ..., I_N, k, k + m).
    poles : sequence of complex
        k poles, k + 1 with ``integral``.
    u_max : float
        Actuator limit used by :func:`control_law`.
    integral : bool
        Design on :func:`integral_model` (the gains then have k + 1 columns).
    """
    _check_convex(model)
    V = (integral_model(model) if integral else model).vertices
    k = V.shape[-2]
    grid_shape = V.shape[:-2]
    m = V.shape[-1] - k
    if m < 1:
        raise DesignError("model", f"vertices of shape {V.shape[-2:]} hold no input column")
    gains = np.zeros(grid_shape + (m, k))
    cl = np.zeros(grid_shape + (k,), dtype=complex)
    for flat, idx in enumerate(np.ndindex(*grid_shape)):
        A, B = V[idx][:, :k], V[idx][:, k:]
        K = place(A, B, poles, label=f"vertex {flat + 1}")
        gains[idx] = K
        cl[idx] = np.sort_complex(np.linalg.eigvals(A - B @ K))
    return TPController(gains=gains, poles=np.asarray(poles, dtype=complex),
                        closed_loop_poles=cl, u_max=float(u_max), integral=integral)


def _check_convex(model):
    if getattr(model, "hull", None) == "orthonormal":
        raise DesignError("tp.hull", "the orthonormal HOSVD basis is not convex: its "
                          "'vertices' are not systems to design for; use snnn, cno, ino or rno")


def lmi_spec(control: ControlConfig) -> LMISpec:
    """What the LMI design must guarantee, from the config's ``[control]`` LMI keys.

    Examples
    --------
    >>> c = ControlConfig(poles=(), sample_time=1e-4, u_max=12.0, method="lmi",
    ...                   decay_rate=0.4)
    >>> lmi_spec(c).decay_rate, lmi_spec(c).bounded()
    (0.4, False)
    """
    C = control.output_matrix
    return LMISpec(decay_rate=control.decay_rate, input_bound=control.input_bound,
                   initial_radius=control.initial_radius,
                   output_matrix=None if C is None else np.array(C, dtype=float),
                   output_bound=control.output_bound)


def design_lmi(model: TPModel, spec: LMISpec, u_max: float, *,
               integral: bool = False) -> TPController:
    """PDC gains for every vertex from one verified LMI problem (:func:`tpgen.control.lmi.lmi_design`).

    Parameters
    ----------
    model : TPModel
    spec : tpgen.control.lmi.LMISpec
    u_max : float
    integral : bool
        Design on :func:`integral_model`; the initial-state ball and an output matrix
        then include the integrator (a zero column is appended to C).
    """
    _check_convex(model)
    if integral:
        model = integral_model(model)
        if spec.output_matrix is not None:
            C = np.asarray(spec.output_matrix, dtype=float)
            spec = dataclasses.replace(spec, output_matrix=np.hstack([C, np.zeros((len(C), 1))]))
    res = lmi_design(model.vertices, spec)
    A, B = flat_vertices(model.vertices)
    grid_shape = model.vertices.shape[:-2]
    cl = np.stack([np.sort_complex(np.linalg.eigvals(a - b @ K))
                   for a, b, K in zip(A, B, res.gains)])
    return TPController(gains=res.gains.reshape(grid_shape + res.gains.shape[1:]),
                        poles=np.zeros(0, dtype=complex),
                        closed_loop_poles=cl.reshape(grid_shape + cl.shape[1:]),
                        u_max=float(u_max), method="lmi", lmi=res, integral=integral)


def blend_gain(model: TPModel, ctrl: TPController, p: ArrayLike) -> np.ndarray:
    """The blended gain K(p) at one point.

    Parameters
    ----------
    model : TPModel
    ctrl : TPController
    p : array_like, shape (N,)
        The scheduling parameters.

    Returns
    -------
    K : ndarray, shape (m, k)

    Notes
    -----
    .. math:: K(p) = \\sum_{i_1 \\ldots i_N} \\prod_n w_{n,i_n}(p_n)\\, K_{i_1 \\ldots i_N}

    with the model's weights (:meth:`TPModel.weight`: linear between grid points,
    clamped outside the domain).
    """
    out = ctrl.gains
    for w in model.weight(p):
        out = np.tensordot(w, out, axes=([0], [0]))
    return out


def control_law(model: TPModel, ctrl: TPController, p: ArrayLike,
                x: ArrayLike) -> np.ndarray:
    """The TP control law at one point: the reference every other form is tested against.

    Parameters
    ----------
    model : TPModel
    ctrl : TPController
    p : array_like, shape (N,)
        The scheduling parameters.
    x : array_like, shape (k,)
        The state.

    Returns
    -------
    u : ndarray, shape (m,)

    Notes
    -----
    .. math:: u = \\operatorname{sat}_{\\pm u_{max}}\\big(-K(p)\\, x\\big)

    with K(p) from :func:`blend_gain`. :func:`control_law_batch` is its batch form,
    :func:`tpgen.verify.sil.float_control_batch` the servo's (scheduled by
    :data:`tpgen.model.servo.SCHED`) and :func:`tpgen.control.simulate.tp_controller` its scalar fast
    path; ``tests/test_law.py`` holds them to it.
    """
    u = -blend_gain(model, ctrl, p) @ np.asarray(x, dtype=float)
    return np.clip(u, -ctrl.u_max, ctrl.u_max)


def control_law_batch(model: TPModel, ctrl: TPController, P: ArrayLike,
                      X: ArrayLike) -> np.ndarray:
    """The TP control law (:func:`control_law`) at many points at once.

    Parameters
    ----------
    model : TPModel
    ctrl : TPController
    P : array_like, shape (M, N)
        Scheduling parameters, one row per point.
    X : array_like, shape (M, k)
        States, one row per point.

    Returns
    -------
    U : ndarray, shape (M, m)
        ``U[i] = control_law(model, ctrl, P[i], X[i])``.

    Notes
    -----
    .. math:: U_i = \\operatorname{sat}_{\\pm u_{max}}\\Big(-\\sum_{i_1 \\ldots i_N}
              \\prod_n w_{n,i_n}(P_{in})\\, K_{i_1 \\ldots i_N} X_i\\Big)

    The gains are contracted with the weights (:meth:`TPModel.weights_batch`) mode by
    mode, as :func:`blend_gain` does for one point.
    """
    X = np.asarray(X, dtype=float)
    ws = model.weights_batch(np.asarray(P, dtype=float).reshape(X.shape[0], model.n_params))
    K = np.tensordot(ws[0], ctrl.gains, axes=([1], [0]))          # (M, I_2, ..., m, k)
    for w in ws[1:]:
        K = np.einsum("ri,ri...->r...", w, K)                     # (M, m, k) at the end
    u = -np.einsum("rjk,rk->rj", K, X)
    return np.clip(u, -ctrl.u_max, ctrl.u_max)
