"""Design stage: quality checks — warnings, with guidance, for a design that works but is
poor.

Each check is a plain function returning a list of strings (empty: nothing to say);
every string says what is wrong and what to change. ``tpgen design`` and ``tpgen emit``
print them as ``tpgen: warning: ...`` (exit 0); ``design --json`` and emit's manifest
carry them as ``"warnings"``.

Checks and thresholds
---------------------
TP error
    :math:`e_{max}/\\bar S >` :data:`TP_ERROR_RATIO` (5 %), with
    :math:`e_{max} = \\max_p \\|S(p) - S_{TP}(p)\\|_2` at the transform's random points
    (``TPModel.error["max"]``) and :math:`\\bar S` (:func:`model_size`) the root mean
    square of :math:`\\|S(p)\\|_F` over the grid points: the model's size per point,
    so the ratio does not depend on the point count (the largest singular value
    :math:`\\sigma_1`, used before, grows as the square root of the point count).
Fixed-point deviation
    :math:`du_{bound}/u_{max} >` :data:`DU_RATIO` (2 %), with ``du_bound`` the plan's proven
    bound on :math:`|u_C - u_{float}|` (emit only: the plan exists there).
NM-TP against NM-LF
    the sampled nonlinear-plant runs of the TP controller and of the linear controller
    of vertex 1: warns when :math:`|\\theta_{TP}(T)| > |\\theta_{LF}(T)|`.
Grid parity
    the transform at ``points − 1`` and ``points + 1`` (same grid kind, same hull),
    judged entry by entry: :math:`\\max_{r,i,j} |V'_{rij} - V_{rij}| / \\min(|V_{rij}|,
    |V'_{rij}|) >` :data:`PARITY_TOL` (100 %: some vertex entry changes by more than its
    own size; entries under :data:`PARITY_FLOOR` of the largest are judged against that
    floor). ``grid = "refined"`` always samples the
    extremum of the equivalent viscosity, so its vertices do not depend on the parity
    (:data:`REFINED_PARITY_TOL`, 1e-6, is what the tests hold it to).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from ..model.config import Config
from ..tp.transform import TPModel
from .design import Designed
from .simulate import sampled_runs

__all__ = ["TP_ERROR_RATIO", "DU_RATIO", "PARITY_TOL", "PARITY_FLOOR",
           "REFINED_PARITY_TOL", "model_size", "tp_error_ratio", "check_tp_error",
           "check_du_bound", "check_nm_cases", "parity_change", "check_parity",
           "design_warnings", "emit_warnings"]

TP_ERROR_RATIO = 0.05       # TP error max / RMS norm of S(p) over the grid
DU_RATIO = 0.02             # du_bound / u_max
PARITY_TOL = 1.0            # max over entries of |V(n±1) - V(n)| / min(|V(n)|, |V(n±1)|)
PARITY_FLOOR = 1e-3         # entries below this fraction of the largest: judged against it
REFINED_PARITY_TOL = 1e-6   # what grid = "refined" keeps (tests)


def model_size(model: TPModel) -> float:
    """The root mean square of :math:`\\|S(p)\\|_F` over the transform's grid points,

    .. math::

       \\bar S = \\sqrt{\\textstyle\\sum_k \\sigma_k^2 / N}
       = \\sqrt{\\textstyle\\frac{1}{N}\\sum_{i=1}^{N} \\|S(p_i)\\|_F^2},

    with :math:`\\sigma_k` the singular values of the first mode's unfolding (their
    squares sum to the squared Frobenius norm of the sampled tensor) and :math:`N` the
    number of grid points. It does not grow with the point count (:math:`\\sigma_1`
    grows as :math:`\\sqrt N`); 0 for an empty model."""
    s = np.asarray(model.singular_values[0], dtype=float)
    n = int(np.prod([len(g) for g in model.grid]))
    return float(np.sqrt(np.sum(s * s) / n)) if n > 0 and s.size else 0.0


def tp_error_ratio(model: TPModel) -> float:
    """:math:`e_{max}/\\bar S`: the TP error max over :func:`model_size`, the RMS norm of
    S(p) over the grid (0 when the model records no error)."""
    e = model.error.get("max")
    size = model_size(model)
    return 0.0 if e is None or size <= 0 else float(e) / size


def check_tp_error(model: TPModel, cfg: Config) -> list[str]:
    """Warn when :func:`tp_error_ratio` > :data:`TP_ERROR_RATIO`."""
    r = tp_error_ratio(model)
    if r <= TP_ERROR_RATIO:
        return []
    hint = ('set tp.grid = "refined" (points where the equivalent viscosity changes fast)'
            if cfg.tp.grid == "uniform" else "raise tp.points")
    return [f"the TP model is poor: its error max {model.error['max']:.4g} is "
            f"{100 * r:.3g} % of the RMS norm of S(p) over the grid ({model_size(model):.4g};"
            f" over {100 * TP_ERROR_RATIO:g} %): the grid misses where the equivalent "
            f"viscosity changes fast; {hint}, or lower friction.sign_gain (a wider peak at "
            f"omega = 0)"]


def check_du_bound(du_bound: float, u_max: float) -> list[str]:
    """Warn when the fixed-point bound :math:`du_{bound}/u_{max}` > :data:`DU_RATIO`."""
    r = du_bound / u_max
    if r <= DU_RATIO:
        return []
    return [f"the fixed-point controller may differ from the float one by up to "
            f"{du_bound:.3g} V ({100 * r:.3g} % of u_max = {u_max:g} V, over "
            f"{100 * DU_RATIO:g} %): declare narrower [fixedpoint] ranges (omega, current) "
            f"that the servo really reaches, or lower the gains (slower control.poles)"]


#: NM-TP within this fraction of the initial offset |θ0| (at least of 1 mrad) of the
#: target has settled: no warning however NM-LF ends (integral action: both ~1e-6 rad).
NM_SETTLED = 1e-3
NM_WORSE_REL = 0.05     # NM-TP warns only when its error exceeds NM-LF's by 5 %


def check_nm_cases(d: Designed, *, duration: float | None = None) -> list[str]:
    """Sampled NM-TP and NM-LF runs (:func:`tpgen.control.simulate.sampled_runs`: the runs
    the fixed-point plan derives its ranges from, simulated once per design); warn when
    the TP controller ends farther from the target than the linear one (by more than
    ``NM_WORSE_REL``), unless it has settled (within ``NM_SETTLED`` |θ0| of the target)."""
    tp, lf = sampled_runs(d, ("nm-tp", "nm-lf"), duration=duration)
    et, el = tp.summary()["abs_theta_error"], lf.summary()["abs_theta_error"]
    settled = NM_SETTLED * max(abs(float(d.cfg.simulation.x0[0])), 1e-3)
    # both at the target, or equal within NM_WORSE_REL: which is closer is noise
    if not et > el * (1.0 + NM_WORSE_REL) or et <= settled:
        return []
    grid = 'set tp.grid = "refined", ' if d.cfg.tp.grid == "uniform" else ""
    return [f"the TP controller does worse than the linear one on the nonlinear plant: "
            f"NM-TP ends at |theta error| {et:.3g} rad, NM-LF at {el:.3g} rad (sampled, "
            f"{tp.t[-1]:g} s): the vertex gains are too different for the blend; {grid}"
            f"lower friction.sign_gain (a smaller peak of the equivalent viscosity at "
            f"omega = 0) or choose slower control.poles"]


def parity_change(cfg: Config, model: TPModel,
                  transform_fn: Callable[[Config, str], TPModel]) -> float:
    """How much the vertices move when ``tp.points`` is one less or one more, entry by
    entry (``transform_fn(cfg, hull)`` is the pipeline's transform).

    .. math::

       \\max_{\\pm} \\max_{r,i,j} \\frac{|V'_{rij} - V_{rij}|}
       {\\max(\\min(|V_{rij}|, |V'_{rij}|),\\; \\epsilon \\min(\\max|V|, \\max|V'|))}

    with :math:`V'` the vertices at ``points ± 1`` and :math:`\\epsilon` =
    :data:`PARITY_FLOOR` (an entry smaller than that fraction of the largest one is judged
    against the floor, so zeros and rounding do not count). A count that leaves the
    config's range is skipped; a transform that fails at n ± 1 counts as infinite
    change."""
    V = model.vertices
    worst = 0.0
    for dn in (-1, 1):
        n = cfg.tp.points + dn
        if n < 2:
            continue
        c = dataclasses.replace(cfg, tp=dataclasses.replace(cfg.tp, points=n))
        try:
            V2 = transform_fn(c, model.hull).vertices
        except Exception:                      # noqa: BLE001 - any failure is a change
            return float("inf")
        if V2.shape != V.shape:
            return float("inf")
        floor = PARITY_FLOOR * min(float(np.max(np.abs(V))), float(np.max(np.abs(V2))))
        scale = np.maximum(np.minimum(np.abs(V), np.abs(V2)), floor or 1.0)
        worst = max(worst, float(np.max(np.abs(V2 - V) / scale)))
    return worst


def check_parity(cfg: Config, model: TPModel,
                 transform_fn: Callable[[Config, str], TPModel]) -> list[str]:
    """Warn when :func:`parity_change` > :data:`PARITY_TOL`."""
    ch = parity_change(cfg, model, transform_fn)
    if ch <= PARITY_TOL:
        return []
    how = ('set tp.grid = "refined": it always samples the extremum of the equivalent '
           'viscosity, so the vertices no longer depend on the parity'
           if cfg.tp.grid == "uniform" else "raise tp.points")
    return [f"the design depends on the grid's parity: tp.points = {cfg.tp.points} ± 1 "
            f"changes a vertex entry by {ch:.3g} times its size (over {PARITY_TOL:g}): "
            f"the uniform grid misses the extremum of the equivalent viscosity near "
            f"omega = 0; {how}"]


def design_warnings(d: Designed, transform_fn: Callable[[Config, str], TPModel], *,
                    simulate: bool = True) -> list[str]:
    """The checks of ``tpgen design``: TP error, grid parity and (``simulate``) NM-TP
    against NM-LF, in that order."""
    out = check_tp_error(d.model, d.cfg) + check_parity(d.cfg, d.model, transform_fn)
    if simulate:
        out += check_nm_cases(d)
    return out


def emit_warnings(d: Designed, du_bound: float,
                  transform_fn: Callable[[Config, str], TPModel]) -> list[str]:
    """The checks of ``tpgen emit``: those of :func:`design_warnings` and the
    fixed-point bound."""
    return design_warnings(d, transform_fn) + check_du_bound(du_bound, d.cfg.control.u_max)
