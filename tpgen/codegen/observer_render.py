"""Emit stage: render a controller module with its fixed-point observer (no file I/O).

:func:`render_with_observer` renders the dsp target's ``<name>.h`` and ``<name>.c`` of
:mod:`tpgen.codegen.render` with ``<name>_observe`` appended
(``templates/observer_fixed.c.j2``, included by ``controller_fixed.c.j2``, in the same
translation unit as the controller's step: it reads the controller's constant block
and weight table through the same lookup). Without an observer the controller's
context has ``observer`` None and renders the same bytes as before.

:func:`observer_context` turns an :class:`~tpgen.codegen.observer_plan.ObserverPlan`
into the template's ``observer``: the coefficient words with their notes, the input
expressions, per state its terms and constants. It makes no arithmetic decision: every
number is the plan's.
"""

from __future__ import annotations

from .observer_plan import BIAS, ObserverPlan
from .plan import FixedPointPlan
from .render import TARGET_TEMPLATES, context_for, jinja_env

__all__ = ["observer_context", "render_with_observer"]


def _input_expr(name: str, i, k: int) -> tuple[str, str]:
    """The C expression of input word k and its comment."""
    src = {"state": f"xhat[{k}]", "u": "u"}.get(i.kind)
    if i.kind == "state":
        return f"{name}_ssat31({src})", f"{i.name}, the controller's word"
    if i.kind == "u":
        return (f"{name}_obs_clamp(u, {i.raw_min}, {i.raw_max})",
                "u, saturated as the controller saturates it")
    j = k
    clamp = f"{name}_obs_clamp(y[{j}], {i.raw_min}, {i.raw_max})"
    if i.offset:
        clamp = f"({clamp} - {i.offset})"
    what = (f"the encoder count ({i.lsb:.9g} rad per count)" if i.kind == "encoder"
            else f"the ADC code ({i.lsb:.9g} A per code, mid-scale {i.offset})")
    return f"{clamp} * {1 << i.pre_shift}", f"{what}, times 2^{i.pre_shift}"


def _coefficient_words(op: ObserverPlan) -> tuple[list[dict], list[dict]]:
    """The coefficient block (G_ik, then its E_r,ik, per state and term) and per state
    the terms with the words' indices."""
    words, rows = [], []
    names = [i.name for i in op.inputs]
    for i in range(op.nx):
        terms = []
        for k in op.terms[i]:
            g_at = len(words)
            words.append({"value": op.G[i][k], "note": f"G[{op.states[i]}][{names[k]}], "
                          f"Q{op.shift[i]}"})
            es = []
            for r in op.blend[i][k]:
                es.append({"r": r, "at": len(words)})
                words.append({"value": op.E[r][i][k], "note": f"E{r}[{op.states[i]}]"
                              f"[{names[k]}], Q{op.shift[i] + 2}"})
            terms.append({"k": k, "G_at": g_at, "E": es})
        rows.append({"i": i, "name": op.states[i], "terms": terms, "shift": op.shift[i],
                     "rnd": op.rnd[i], "unbias": op.unbias[i], "lo": op.out_min[i],
                     "hi": op.out_max[i], "acc_frac": op.acc_frac[i]})
    if not words:
        words.append({"value": 0, "note": "unused: every coefficient is 0"})
    return words, rows


def observer_context(op: ObserverPlan, plan: FixedPointPlan) -> dict:
    """The template's ``observer`` (module docstring)."""
    words, rows = _coefficient_words(op)
    inputs, sensors = [], []
    for k, i in enumerate(op.inputs):
        y_at = k - op.nx - 1
        expr, note = _input_expr(plan.name, i, y_at if y_at >= 0 else k)
        inputs.append({"expr": expr, "note": note})
        if y_at >= 0:
            sensors.append({"name": i.name, "what": f"y[{y_at}] {note.split(', times')[0]}"})
    used = {k for ts in op.terms for k in ts}
    vertices = sorted({r for b in op.blend for rs in b for r in rs})
    return {"nx": op.nx, "ny": op.ny, "words": words, "rows": rows, "inputs": inputs,
            "sensors": sensors, "unused": [k for k in range(len(op.inputs)) if k not in used],
            "weighted": bool(vertices), "vertices": vertices, "bias": BIAS,
            "states_q": [plan.inputs[j].frac_bits for j in range(op.nx)],
            "acc_frac": list(op.acc_frac), "shift": list(op.shift)}


def _uses(ctx: dict, obs: dict) -> dict:
    """The controller's primitives plus the observer's (the multiplies; with a blend
    the table lookup's)."""
    u = dict(ctx["uses"])
    u["mull"] = u["mull"] or any(r["terms"] for r in obs["rows"])
    u["mlal"] = u["mlal"] or any(len(r["terms"]) > 1 for r in obs["rows"])
    if obs["weighted"]:
        lut = ctx["lut"]
        u["mmlar"] = True
        u["mmla"] = u["clz"] = True
        u["lerp16"] = u["lerp16"] or lut["row_format"] == "packed16"
    if ctx["rnd32"] and u["hi32"] is None and (u["mmul"] or u["mmlar"] or u["mmla"]):
        u["hi32"] = "portable"
    return u


def render_with_observer(plan: FixedPointPlan, op: ObserverPlan,
                         model_sha256: str) -> dict:
    """``<name>.h`` and ``<name>.c`` (file name → bytes) of the dsp target with the
    observer ``<name>_observe``."""
    ctx = context_for(plan, "dsp", model_sha256)
    obs = observer_context(op, plan)
    if obs["weighted"] and not ctx["lut"]["rows"]:
        raise ValueError("the observer blends vertices but the controller has no table")
    ctx["observer"] = obs
    ctx["uses"] = _uses(ctx, obs)
    env = jinja_env()
    return {out.format(name=plan.name): env.get_template(tpl).render(ctx).encode()
            for tpl, out in TARGET_TEMPLATES["dsp"]}
