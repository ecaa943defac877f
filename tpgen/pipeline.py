"""Pipeline glue: config → servo model → TP transform → design → certificate, as plain
functions."""

from __future__ import annotations

import dataclasses

from .control import quality
from .control.certify import Certificate, certify
from .model.config import Config
from .control.design import Designed, design, design_lmi, integral_model, linear_variant
from .codegen.emit import emit_servo
from .errors import ConfigError, DesignError, TransformError
from .codegen.fixedpoint import plan_servo
from .control.lmi import max_decay_rate
from .model.servo import servo_lpv
from .tp.transform import TPModel, refined_grid, transform

__all__ = ["Designed", "AUTO_HULLS", "design_servo", "certify_servo", "stability_gate",
           "linear_variant", "plan_servo", "emit_servo", "quality_warnings"]

AUTO_HULLS = ("snnn", "cno", "ino", "rno")     # the convex hulls ``hull = "auto"`` tries


def design_servo(cfg: Config) -> Designed:
    """Run the model, transform and design stages for a servo config.

    ``control.method = "lmi"`` designs the PDC gains by :func:`tpgen.control.design.design_lmi`;
    with ``tp.hull = "auto"`` on each hull of :data:`AUTO_HULLS`, keeping the one whose
    LMI conditions reach the largest decay rate (the requested one or more).
    """
    c = cfg.control
    if c.method == "place":
        model = _transform(cfg, cfg.tp.hull)
        return Designed(cfg=cfg, model=model, ctrl=design(model, c.poles, c.u_max,
                                                          integral=c.integral))
    if cfg.tp.hull != "auto":
        model = _transform(cfg, cfg.tp.hull)
        return Designed(cfg=cfg, model=model, ctrl=design_lmi(model, c.lmi, c.u_max,
                                                              integral=c.integral))
    report, models = [], {}
    for h in AUTO_HULLS:
        model = _transform(cfg, h)
        V = (integral_model(model) if c.integral else model).vertices
        alpha, capped = max_decay_rate(V, dataclasses.replace(c.lmi, decay_rate=0.0))
        feasible = alpha is not None and alpha >= c.lmi.decay_rate
        report.append({"hull": h, "feasible": feasible, "max_decay_rate": alpha,
                       "capped": capped})
        models[h] = model
    ok = [r for r in report if r["feasible"]]
    if not ok:
        reach = ", ".join(f"{r['hull']} " + ("infeasible" if r["max_decay_rate"] is None
                                             else f"{r['max_decay_rate']:.4g}")
                          for r in report)
        raise DesignError("control.decay_rate", f"LMI design infeasible on every hull for "
                          f"decay rate {c.lmi.decay_rate:g} 1/s (largest reachable: {reach})")
    best = max(ok, key=lambda r: r["max_decay_rate"])        # first of equals: AUTO order
    model = models[best["hull"]]
    return Designed(cfg=cfg, model=model, ctrl=design_lmi(model, c.lmi, c.u_max,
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
    return certify(d.design_model, d.ctrl.gains, d.cfg.control.sample_time, solver=solver)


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
    fz = cert.frozen
    if not fz.continuous_stable:
        key = "control.poles" if d.ctrl.method == "place" else "control.method"
        raise DesignError(key, f"the closed loop is unstable: max Re(eig) = "
                          f"{max([fz.continuous_max_real] + fz.vertex_continuous_max_real):.4g}"
                          f" 1/s (worst frozen blend at omega = {_at(fz.continuous_at)})")
    if not fz.sampled_stable:
        ts = d.cfg.control.sample_time
        rho = max([fz.sampled_max_abs] + fz.vertex_sampled_max_abs)
        raise DesignError("control.sample_time", f"the sampled loop at {ts:g} s is "
                          f"unstable: max |eig| = {rho:.6g} >= 1 (worst frozen blend at "
                          f"omega = {_at(fz.sampled_at)}); sample faster")
    if cert.certified:
        return []
    why = cert.continuous.reason or cert.sampled.reason
    if require_certificate:
        raise DesignError("--require-certificate", f"the controller is stable at every "
                          f"frozen parameter but not certified: {why}")
    return [f"the controller is stable at every frozen parameter but its stability is not "
            f"certified: {why}"]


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
