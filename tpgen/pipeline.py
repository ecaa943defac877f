"""Pipeline glue: config → servo model → TP transform → design → certificate, as plain
functions."""

from __future__ import annotations

import dataclasses

import numpy as np

from .control import quality
from .control.certify import Certificate, certify, ultimate_bound, unsaturated_level
from .model.config import Config
from .control.design import (Designed, design, design_lmi, integral_model, linear_variant,
                             lmi_spec)
from .codegen.emit import emit_servo, observer_for
from .errors import ConfigError, DesignError, TransformError, UncontrollableError
from .codegen.fixedpoint import plan_servo
from .control.lmi import max_decay_rate
from .control.observer import ObserverCertificate, design_observer
from .control.plantloop import UNSAFE_FLAG, PlantCheck, plant_loop_check
from .codegen.bitexact import quantised_gains
from .codegen.plan import FixedPointPlan
from .tp.inclusion import hull_excess
from .model.servo import check_breakaway, friction_stiffness, servo_lpv
from .tp.transform import TPModel, refined_grid, transform

__all__ = ["Designed", "AUTO_HULLS", "design_servo", "certify_servo", "stability_gate",
           "stability_warnings", "plant_check", "plant_gate", "plant_warnings",
           "certificate_record", "linear_variant", "plan_servo", "emit_servo",
           "observer_for", "quality_warnings"]

AUTO_HULLS = ("snnn", "cno", "ino", "rno")     # the convex hulls ``hull = "auto"`` tries


def design_servo(cfg: Config) -> Designed:
    """Run the model, transform and design stages for a servo config.

    ``control.method = "lmi"`` designs the PDC gains by :func:`tpgen.control.design.design_lmi`;
    with ``tp.hull = "auto"`` on each hull of :data:`AUTO_HULLS`, keeping the one whose
    LMI conditions reach the largest decay rate (the requested one or more).

    With ``[sensors]`` estimating a state, the TP observer is designed on the same
    model (:func:`tpgen.control.observer.design_observer`).

    A servo whose friction at rest the motor cannot overcome is refused first
    (:func:`tpgen.model.servo.check_breakaway`); a vertex found uncontrollable is
    reported with the friction keys that make it so stiff
    (:func:`tpgen.model.servo.friction_stiffness`): the friction term is the only entry
    of A(ω) that changes from vertex to vertex.
    """
    check_breakaway(cfg.servo, cfg.control.u_max)
    try:
        d = _design(cfg)
    except UncontrollableError as exc:
        p, w, keys = friction_stiffness(cfg.servo, cfg.tp.domain)
        a22 = exc.A[1, 1] if exc.A is not None else p
        raise DesignError(exc.key, f"{exc.message}: its friction term a22 = {a22:.4g} 1/s "
                          f"(the equivalent viscosity reaches {p:.4g} 1/s at omega = "
                          f"{w:.4g} rad/s) against the motor's Kt/J = "
                          f"{cfg.servo.motor.Kt / cfg.servo.motor.J:.4g} 1/s; check "
                          f"{', '.join(keys)}") from None
    if cfg.sensors.full_state:
        return d
    return dataclasses.replace(d, observer=design_observer(d.model, cfg.sensors,
                                                           cfg.control.sample_time))


def _design(cfg: Config) -> Designed:
    c = cfg.control
    if c.method == "place":
        model = _transform(cfg, cfg.tp.hull)
        return Designed(cfg=cfg, model=model, ctrl=design(model, c.poles, c.u_max,
                                                          integral=c.integral))
    spec = lmi_spec(c)
    if cfg.tp.hull != "auto":
        model = _transform(cfg, cfg.tp.hull)
        return Designed(cfg=cfg, model=model, ctrl=design_lmi(model, spec, c.u_max,
                                                              integral=c.integral))
    report, models = [], {}
    for h in AUTO_HULLS:
        model = _transform(cfg, h)
        V = (integral_model(model) if c.integral else model).vertices
        # one cap for every hull (a rate beyond the sampling rate means nothing for the
        # sampled loop): without input or output bounds the LMIs reach any rate, and
        # each hull's own cap would decide the choice
        alpha, capped = max_decay_rate(V, dataclasses.replace(spec, decay_rate=0.0),
                                       cap=1.0 / c.sample_time)
        feasible = alpha is not None and alpha >= spec.decay_rate
        report.append({"hull": h, "feasible": feasible, "max_decay_rate": alpha,
                       "capped": capped})
        models[h] = model
    ok = [r for r in report if r["feasible"]]
    if not ok:
        reach = ", ".join(f"{r['hull']} " + ("infeasible" if r["max_decay_rate"] is None
                                             else f"{r['max_decay_rate']:.4g}")
                          for r in report)
        raise DesignError("control.decay_rate", f"LMI design infeasible on every hull for "
                          f"decay rate {spec.decay_rate:g} 1/s (largest reachable: {reach})")
    best = max(ok, key=lambda r: r["max_decay_rate"])        # first of equals: AUTO order
    model = models[best["hull"]]
    return Designed(cfg=cfg, model=model, ctrl=design_lmi(model, spec, c.u_max,
                                                          integral=c.integral),
                    hulls=report)


def quality_warnings(d: Designed, du_bound: float | None = None) -> list[str]:
    """The design quality warnings (:mod:`tpgen.control.quality`): TP error, grid parity,
    NM-TP against NM-LF and, with the plan's ``du_bound`` (emit), the fixed-point bound."""
    if du_bound is None:
        return quality.design_warnings(d, _transform)
    return quality.emit_warnings(d, du_bound, _transform)


def certify_servo(d: Designed, *, solver: bool = True) -> Certificate:
    """The stability certificate of a designed servo at its sample time
    (:func:`tpgen.control.certify.certify`)."""
    return certify(d.design_model, d.ctrl.gains, d.cfg.control.sample_time, solver=solver,
                   integral=d.ctrl.integral)


def stability_gate(d: Designed, cert: Certificate, *,
                   require_certificate: bool = False) -> list[str]:
    """Refuse a controller known to be unstable; return the warnings for one that is
    stable but not certified.

    Raises
    ------
    DesignError
        A vertex loop or a frozen blend is unstable in continuous time (key
        ``control.poles``, or ``control.method`` for an LMI design) or only when
        sampled (key ``control.sample_time``); or ``require_certificate`` and the loop
        is not certified.
    """
    found = _frozen_finding(d, cert)
    if found is not None:
        raise DesignError(*found)
    if cert.certified:
        return []
    why = cert.continuous.reason or cert.sampled.reason
    if require_certificate:
        raise DesignError("--require-certificate", f"the controller is stable at every "
                          f"frozen parameter but not certified: {why}")
    return [f"the controller is stable at every frozen parameter but its stability is not "
            f"certified: {why}"]


def stability_warnings(d: Designed, cert: Certificate) -> list[str]:
    """What :func:`stability_gate` refuses, as a warning (``tpgen design``, which reports
    the design whatever it is): the unstable frozen loop, continuous or sampled, with the
    key that fixes it in brackets; empty when every frozen loop is stable."""
    found = _frozen_finding(d, cert)
    return [] if found is None else [f"{found[1]} [{found[0]}]"]


def _frozen_finding(d: Designed, cert: Certificate) -> tuple[str, str] | None:
    """(key, one line) for a vertex loop or frozen blend of the TP model that is unstable:
    in continuous time (``control.poles``, ``control.method`` for an LMI design), else
    only when sampled (``control.sample_time``); None when all are stable."""
    fz = cert.frozen
    if not fz.continuous_stable:
        key = "control.poles" if d.ctrl.method == "place" else "control.method"
        return key, (f"the closed loop is unstable: max Re(eig) = "
                     f"{max([fz.continuous_max_real] + fz.vertex_continuous_max_real):.4g}"
                     f" 1/s (worst frozen blend at omega = {_at(fz.continuous_at)})")
    if not fz.sampled_stable:
        ts = d.cfg.control.sample_time
        rho = max([fz.sampled_max_abs] + fz.vertex_sampled_max_abs)
        return "control.sample_time", (f"the sampled loop at {ts:g} s is unstable: max "
                                       f"|eig| = {rho:.6g} >= 1 (worst frozen blend at "
                                       f"omega = {_at(fz.sampled_at)}); sample faster")
    return None


def certificate_record(cert: Certificate, check: PlantCheck, d: Designed | None = None,
                       plan: FixedPointPlan | None = None,
                       observer: ObserverCertificate | None = None) -> dict:
    """The manifest's ``certificate``: the certificate's summary with the polytope's
    ``inclusion`` of the plant, the ``region`` where no gain saturates
    (:func:`tpgen.control.certify.unsaturated_level`, the V level inside which the decay
    is claimed) and, given
    the design and its plan, the ``floor``
    (:func:`tpgen.control.certify.ultimate_bound` at the plan's ``du_bound``: the level
    of V = xᵀPx the loop is proved to enter and stay in, and the per-state ``ball``);
    given the TP observer's certificate, its record as ``observer``
    (:meth:`tpgen.control.observer.ObserverCertificate.to_dict`).

    A certificate proves decay for the plant only where the plant lies in the polytope:
    when it does not, the verdict is "not certified" and the reason says where the plant
    leaves it (the proved rate is kept as ``model_decay_rate``, for the TP model)."""
    out = dict(cert.summary())
    if d is not None and cert.sampled.certified:
        out["region"] = unsaturated_level(cert.sampled.P, d.ctrl.gains, d.ctrl.u_max)
    if d is not None and plan is not None:
        ub = ultimate_bound(cert, d.design_model, plan.du_bound, d.cfg.control.sample_time)
        out["floor"] = None if ub is None else ub["V"]
        out["ball"] = None if ub is None else [float(v) for v in ub["ball"]]
    inc = check.inclusion
    out["inclusion"] = {k: v for k, v in inc.to_dict().items()
                        if k in ("holds", "worst_point", "worst_excess")}
    if not inc.holds and out.get("verdict") == "certified":
        out["verdict"] = "not certified"
        out["reason"] = (f"certified for the TP model only: the plant leaves the polytope "
                         f"at omega = {_at(inc.worst_point)} rad/s by {inc.worst_excess:.4g}")
        out["model_decay_rate"] = out.pop("decay_rate")
        out["decay_rate"] = None
    if observer is not None:
        out["observer"] = observer.to_dict()
    return out


def plant_check(d: Designed, plan: FixedPointPlan | None = None) -> PlantCheck:
    """The frozen plant loop and the polytope inclusion (:mod:`tpgen.control.plantloop`)
    with the controller's blended gains: the plan's weight table (quantised, as the
    emitted module computes them) when ``plan`` is given, else the model's weights."""
    if plan is None:
        return plant_loop_check(d)
    j = plan.sched[0]
    frac = plan.inputs[j].frac_bits
    scale = 2.0 ** -np.asarray(plan.gain_frac, dtype=float)

    def table_gains(w):
        X = np.zeros((len(w), plan.nx), dtype=np.int64)
        X[:, j] = np.round(np.asarray(w) * 2.0 ** frac).astype(np.int64)
        return -quantised_gains(plan, X) * scale        # the C computes u = +Σ K_j x_j
    return plant_loop_check(d, table_gains, label="table")


def plant_gate(d: Designed, check: PlantCheck, *, unsafe: bool = False) -> list[str]:
    """Refuse a controller whose frozen *plant* loop is unstable at some velocity of the
    domain; return the warnings for one that is stable (or emitted with ``unsafe``).

    Raises
    ------
    DesignError
        The plant loop is unstable and not ``unsafe``. The key names what fixes it: a
        plant outside the TP polytope where it is unstable → ``tp.grid`` (a uniform grid
        that misses the peak of p(ω)) or ``tp.points``; inside it → ``control.poles``
        (``control.method`` for an LMI design) or, for the sampled loop only,
        ``control.sample_time``.
    """
    out = []
    key, msg = _plant_finding(d, check) if not check.stable else (None, "")
    if not check.inclusion.holds and key not in ("tp.grid", "tp.points"):
        inc = check.inclusion
        by = (f"by {inc.worst_excess:.4g} ({100 * inc.worst_excess_rel:.3g} % of the "
              f"polytope's size)" if np.isfinite(inc.worst_excess) else
              "(its matrix is not finite there: the exact sign's p(0) = -inf)")
        out.append(f"the plant leaves the TP polytope at omega = {_at(inc.worst_point)} "
                   f"rad/s {by}: a certificate holds for the TP model only; "
                   f"{_fix_inclusion(d)}")
    if check.stable:
        return out
    if not unsafe:
        raise DesignError(key, msg + f" (or emit anyway with {UNSAFE_FLAG})")
    return [f"emitted with {UNSAFE_FLAG}: {msg}"] + out


#: A TP model error above this fraction of the polytope's size at the point where the
#: plant loop is unstable blames the grid (the weights), not the gains.
TP_MISS = 0.05


def plant_warnings(d: Designed, check: PlantCheck) -> list[str]:
    """What :func:`plant_gate` says, as warnings (``tpgen design``): the finding that
    makes emit refuse, with its key in brackets, then the inclusion warning."""
    try:
        return plant_gate(d, check)
    except DesignError as exc:
        return [f"{exc.message} [{exc.key}]"] + plant_gate(d, check, unsafe=True)[1:]


def _fix_inclusion(d: Designed) -> str:
    if d.cfg.tp.grid == "uniform":
        return (f"the uniform grid of {d.cfg.tp.points} points misses the extremum of the "
                "equivalent viscosity; set tp.grid = \"refined\"")
    return "raise tp.points or lower tp.tol (keep more singular values)"


def _plant_finding(d: Designed, check: PlantCheck) -> tuple[str, str]:
    """(key, one line): why the plant loop is unstable and what to change."""
    cont = check.continuous_max_real >= 0.0
    w = check.continuous_at if cont else check.sampled_at
    what = (f"max Re(eig) = {check.continuous_max_real:.4g} 1/s" if cont else
            f"max |eig| = {check.sampled_max_abs:.6g} at sample time "
            f"{d.cfg.control.sample_time:g} s")
    head = f"the plant's closed loop is unstable at omega = {w:.6g} rad/s ({what})"
    S = d.model.vertices
    a22 = S[..., 1, 1].ravel()
    p = float(d.cfg.servo.p(w))
    excess, size, _ = hull_excess(S.reshape((-1,) + S.shape[-2:]), _plant_S(d, w))
    exc = float(excess[0])
    if exc > 1e-9 * max(1.0, float(np.abs(a22).max())):
        why = (f"the plant's a22 = p(omega) = {p:.6g} lies outside the TP vertices' "
               f"[{a22.min():.6g}, {a22.max():.6g}]")
        key = "tp.grid" if d.cfg.tp.grid == "uniform" else "tp.points"
        return key, f"{head}: {why}; {_fix_inclusion(d)}"
    err = float(np.linalg.norm(d.model.evaluate_batch(np.array([[w]]))[0] - _plant_S(d, w)[0]))
    if err > TP_MISS * size:
        key = "tp.grid" if d.cfg.tp.grid == "uniform" else "tp.points"
        return key, (f"{head}: the controller's weights miss the plant there (the TP "
                     f"model's error at that omega is {err:.4g}, {100 * err / size:.3g} % of "
                     f"the polytope's size); " + ("set tp.grid = \"refined\"" if key ==
                                                  "tp.grid" else "raise tp.points"))
    if cont:
        key = "control.poles" if d.ctrl.method == "place" else "control.method"
        return key, (f"{head}, inside the TP polytope: the blended gains do not stabilise "
                     f"the plant there; change {key} (an LMI design with a decay rate "
                     "certifies every vertex pair)")
    return "control.sample_time", f"{head}: sample faster"


def _plant_S(d: Designed, w: float) -> np.ndarray:
    """The plant's [A(ω) B] at one ω, shape (1, 3, 4)."""
    return servo_lpv(d.cfg.servo)(np.array([[w]]))


def _at(p) -> str:
    return ", ".join(f"{v:.6g}" for v in p)


def _refined(cfg: Config, points: int):
    """The refined grid of ``tp.grid = "refined"`` (:func:`tpgen.tp.transform.refined_grid`)
    over the servo's equivalent viscosity."""
    a, b = cfg.tp.domain
    return refined_grid(cfg.servo.p, a, b, points)


def _transform(cfg: Config, hull: str) -> TPModel:
    tp = cfg.tp
    try:
        grid = [tp.points] if tp.grid == "uniform" else [_refined(cfg, tp.points)]
        return transform(servo_lpv(cfg.servo), [tp.domain], grid, keep=tp.keep,
                         tol=tp.tol if tp.keep is None else None, hull=hull)
    except TransformError as exc:
        if exc.key == "grid" and tp.grid == "refined":
            raise ConfigError("tp.points", exc.message) from None
        if exc.key == "S" and tp.grid == "refined":
            raise ConfigError("tp.grid", "\"refined\" samples the extremum of the "
                              "equivalent viscosity, which is infinite at ω = 0 for this "
                              "friction model (exact sign): use friction.sign = \"smooth\""
                              " or tp.grid = \"uniform\" with an even point count") from None
        if exc.key == "S":       # p(ω) infinite: the grid samples ω = 0 with an exact sign
            raise ConfigError("tp.points", f"{exc.message}: the equivalent viscosity is "
                              "infinite at ω = 0 for this friction model; choose a grid "
                              "that does not sample ω = 0 (an even number of points on a "
                              "symmetric domain)") from None
        if exc.key == "keep":
            raise ConfigError("tp.keep", exc.message) from None
        raise
