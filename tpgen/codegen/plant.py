"""Emit stage: the nonlinear servo plant as C, for host-side HIL and fast SIL.

``tpgen emit --target plant`` writes ``<name>_plant.c/.h`` (double precision, libm,
RK4 with the same substeps and operation order as :func:`tpgen.control.simulate.rk4`) — the
model a HIL rig runs against a real controller board. :mod:`tpgen.verify.compiled` builds and
loads it for the closed loops of SIL and the sweeps.
"""

from __future__ import annotations

import hashlib
import os

from .. import __version__
from .emit import EmitResult, emit_files
from .render import jinja_env
from .misra_record import markers, misra_record
from ..model.config import Config
from ..model.friction import FRICTION_MODELS, friction_c
from ..control.sampled import rk4_c
from ..control.simulate import rk4_substeps

__all__ = ["PARAM_NAMES", "plant_params", "render_plant", "emit_plant"]

PARAM_NAMES = ("J", "Kt", "Ke", "Ra", "La", "Fc", "Fs", "Fv", "ws", "delta", "sign_gain", "Ts")


def plant_params(cfg: Config) -> dict:
    """The plant's parameter set (SI units) from a config."""
    m, f = cfg.servo.motor, cfg.servo.friction
    return {"J": m.J, "Kt": m.Kt, "Ke": m.Ke, "Ra": m.Ra, "La": m.La, "Fc": f.Fc, "Fs": f.Fs,
            "Fv": f.Fv, "ws": f.ws, "delta": f.delta,
            "sign_gain": f.sign_gain if f.sign_gain is not None else 0.0,
            "Ts": cfg.control.sample_time}


def render_plant(cfg: Config) -> dict:
    """``<name>_plant.h`` and ``<name>_plant.c`` as bytes."""
    fr = cfg.servo.friction
    substeps = rk4_substeps(cfg.control.sample_time)
    ctx = {"name": cfg.name, "NAME": cfg.name.upper(), "generator_version": __version__,
           "model_sha256": cfg.sha256(), "sample_time_s": cfg.control.sample_time,
           "substeps": substeps, "friction_model": fr.model,
           "friction_doc": FRICTION_MODELS[fr.model].formula,
           "friction_c": friction_c(fr.model),
           "rk4_c": rk4_c(f"{cfg.name}_plant_f(&pl->p, ", "pl->x", str(substeps),
                          f"pl->p.Ts / {substeps}.0"),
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
