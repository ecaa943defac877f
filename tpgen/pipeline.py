"""Pipeline glue: config → servo model → TP transform → design → certificate, as plain
functions."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from .config import Config
from .design import TPController, design, design_lmi
from .errors import ConfigError, DesignError, TransformError
from .servo import servo_lpv
from .transform import TPModel, transform

__all__ = ["Designed", "AUTO_HULLS", "design_servo", "certify_servo", "stability_gate",
           "linear_variant", "plan_servo", "emit_servo"]

AUTO_HULLS = ("snnn", "cno", "ino", "rno")     # the convex hulls ``hull = "auto"`` tries


@dataclass
class Designed:
    """A config with its TP model and per-vertex controller.

    ``hulls`` (``tp.hull = "auto"``): per hull tried, ``{"hull", "feasible",
    "max_decay_rate", "capped"}``; the model is the one on the chosen hull.
    """

    cfg: Config
    model: TPModel
    ctrl: TPController
    hulls: list = field(default_factory=list)


def design_servo(cfg: Config) -> Designed:
    """Run the model, transform and design stages for a servo config.

    ``control.method = "lmi"`` designs the PDC gains by :func:`tpgen.design.design_lmi`;
    with ``tp.hull = "auto"`` on each hull of :data:`AUTO_HULLS`, keeping the one whose
    LMI conditions reach the largest decay rate (the requested one or more).
    """
    c = cfg.control
    if c.method == "place":
        model = _transform(cfg, cfg.tp.hull)
        return Designed(cfg=cfg, model=model, ctrl=design(model, c.poles, c.u_max))
    if cfg.tp.hull != "auto":
        model = _transform(cfg, cfg.tp.hull)
        return Designed(cfg=cfg, model=model, ctrl=design_lmi(model, c.lmi, c.u_max))
    from .lmi import max_decay_rate
    report, models = [], {}
    for h in AUTO_HULLS:
        model = _transform(cfg, h)
        alpha, capped = max_decay_rate(model.vertices, dataclasses.replace(c.lmi,
                                                                           decay_rate=0.0))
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
    return Designed(cfg=cfg, model=model, ctrl=design_lmi(model, c.lmi, c.u_max),
                    hulls=report)


def certify_servo(d: Designed, *, solver: bool = True):
    """The stability certificate of a designed servo at its sample time
    (:func:`tpgen.certify.certify`)."""
    from .certify import certify
    return certify(d.model, d.ctrl.gains, d.cfg.control.sample_time, solver=solver)


def stability_gate(d: Designed, cert, *, require_certificate: bool = False) -> list[str]:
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


def _transform(cfg: Config, hull: str) -> TPModel:
    tp = cfg.tp
    try:
        return transform(servo_lpv(cfg.servo), [tp.domain], [tp.points], keep=tp.keep,
                         tol=tp.tol if tp.keep is None else None, hull=hull)
    except TransformError as exc:
        if exc.key == "S":       # p(ω) infinite: the grid samples ω = 0 with an exact sign
            raise ConfigError("tp.points", f"{exc.message}: the equivalent viscosity is "
                              "infinite at ω = 0 for this friction model; choose a grid "
                              "that does not sample ω = 0 (an even number of points on a "
                              "symmetric domain)") from None
        if exc.key == "keep":
            raise ConfigError("tp.keep", exc.message) from None
        raise


def linear_variant(d: Designed) -> Designed:
    """The linear-feedback controller of the published LF cases: vertex 1 and K¹ only,
    as a one-vertex TP model (weight ≡ 1), named ``<name>_lf``."""
    import copy
    import dataclasses

    import numpy as np

    m = d.model
    V1 = m.vertices.reshape((-1,) + m.vertices.shape[-2:])[:1]
    K1 = d.ctrl.gains.reshape((-1,) + d.ctrl.gains.shape[-2:])[:1]
    model = dataclasses.replace(m, vertices=V1, ranks=(1,),
                                grid_weights=[np.ones((len(m.grid[0]), 1))])
    ctrl = dataclasses.replace(d.ctrl, gains=K1, closed_loop_poles=d.ctrl.closed_loop_poles
                               .reshape(-1, d.ctrl.closed_loop_poles.shape[-1])[:1])
    raw = copy.deepcopy(d.cfg.raw)
    raw["name"] = f"{d.cfg.name}_lf"[:31]
    cfg = dataclasses.replace(d.cfg, name=raw["name"], raw=raw)
    return Designed(cfg=cfg, model=model, ctrl=ctrl)


def plan_servo(d: Designed):
    """The fixed-point plan, with default ranges from the published cases simulated.

    The ranges a config does not declare come from the three closed-loop cases run as
    the sampled loop (zero-order hold at the controller's sample time, fixed-step RK4
    between samples, every sample recorded): the loop the C code runs. Its cost is fixed
    by the number of samples, whatever the friction: the continuous-control LSODA run
    chatters at ω = 0 with an exact sign and takes minutes.
    """
    from .fixedpoint import default_ranges, make_plan
    from .servo import STATE_NAMES
    from .simulate import run_case

    sims = []
    if any(n not in d.cfg.fixedpoint.ranges for n in STATE_NAMES):
        sims = [run_case(d.cfg, d.model, d.ctrl, c, sampled=True)
                for c in ("lm-lf", "nm-lf", "nm-tp")]
    return make_plan(d.cfg, d.model, d.ctrl, default_ranges(d.cfg, sims))


def emit_servo(d: Designed, target: str, out_dir, *, force: bool = False, plan=None,
               certificate: dict | None = None):
    """Plan, render and write the controller module for ``target``; ``certificate`` (a
    :meth:`tpgen.certify.Certificate.summary`) is recorded in the manifest."""
    from .emit import emit_files, manifest_for, render

    plan = plan_servo(d) if plan is None else plan
    files = render(d.cfg, plan, target)
    manifest = manifest_for(d.cfg, plan, target, files)
    if certificate is not None:
        manifest["certificate"] = certificate
    return emit_files(out_dir, files, manifest, force=force)
