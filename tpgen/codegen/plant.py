"""Emit stage: the nonlinear servo plant as C, for host-side HIL and fast SIL.

``tpgen emit --target plant`` writes ``<name>_plant.c/.h`` (double precision, libm,
RK4 with the same substeps and operation order as :func:`tpgen.control.simulate.rk4`) — the
model a HIL rig runs against a real controller board. :mod:`tpgen.verify.compiled` builds and
loads it for the closed loops of SIL and the sweeps.
"""

from __future__ import annotations

import hashlib
import os
import re

from .. import __version__
from .emit import EmitResult, emit_files, jinja_env
from .misra_record import markers, misra_record
from ..model.config import Config
from ..model.friction import FRICTION_MODELS
from ..control.simulate import rk4_substeps

__all__ = ["PARAM_NAMES", "plant_params", "friction_c", "render_plant", "emit_plant"]

PARAM_NAMES = ("J", "Kt", "Ke", "Ra", "La", "Fc", "Fs", "Fv", "ws", "delta", "sign_gain", "Ts")


def plant_params(cfg: Config) -> dict:
    """The plant's parameter set (SI units) from a config."""
    m, f = cfg.servo.motor, cfg.servo.friction
    return {"J": m.J, "Kt": m.Kt, "Ke": m.Ke, "Ra": m.Ra, "La": m.La, "Fc": f.Fc, "Fs": f.Fs,
            "Fv": f.Fv, "ws": f.ws, "delta": f.delta,
            "sign_gain": f.sign_gain if f.sign_gain is not None else 0.0,
            "Ts": cfg.control.sample_time}


def friction_c(model: str, prefix: str = "p->") -> list[str]:
    """The C statements after the sign ``s`` of the plant's friction function: the
    law of :data:`tpgen.model.friction.FRICTION_MODELS` written once, its parameters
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


def render_plant(cfg: Config) -> dict:
    """``<name>_plant.h`` and ``<name>_plant.c`` as bytes."""
    fr = cfg.servo.friction
    ctx = {"name": cfg.name, "NAME": cfg.name.upper(), "generator_version": __version__,
           "model_sha256": cfg.sha256(), "sample_time_s": cfg.control.sample_time,
           "substeps": rk4_substeps(cfg.control.sample_time), "friction_model": fr.model,
           "friction_doc": FRICTION_MODELS[fr.model].formula,
           "friction_c": friction_c(fr.model),
           "smooth_sign": fr.sign_gain is not None, "misra": markers(),
           "p": {k: repr(float(v)) for k, v in plant_params(cfg).items()}}
    env = jinja_env()
    return {f"{cfg.name}_plant.h": env.get_template("plant.h.j2").render(ctx).encode(),
            f"{cfg.name}_plant.c": env.get_template("plant.c.j2").render(ctx).encode()}


def emit_plant(cfg: Config, out_dir: str | os.PathLike[str], *,
               force: bool = False) -> EmitResult:
    """Write the plant module and its manifest (``target = "plant"``)."""
    files = render_plant(cfg)
    manifest = {"name": cfg.name, "target": "plant", "generator": "tpgen",
                "generator_version": __version__, "model_sha256": cfg.sha256(),
                "sample_time_s": cfg.control.sample_time,
                "substeps": rk4_substeps(cfg.control.sample_time),
                "params": plant_params(cfg), "model": cfg.to_dict(),
                "files": {n: hashlib.sha256(b).hexdigest() for n, b in sorted(files.items())},
                "misra": misra_record(files)}
    return emit_files(out_dir, files, manifest, force=force)
