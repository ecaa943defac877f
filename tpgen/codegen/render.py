"""Emit stage: render the Jinja2 templates from a fixed-point plan (no file I/O).

:func:`render_plan` turns a :class:`tpgen.codegen.plan.FixedPointPlan` into the module's
``<name>.h`` and ``<name>.c`` (file name → bytes). Rendering is deterministic: the same
plan, target and model hash always give the same bytes, so :mod:`tpgen.codegen.emit`
writes what this renders, and :meth:`tpgen.codegen.manifest.Module.from_dir` renders a
loaded module's plan again and compares (a module is trusted only when its files are
what its own plan renders).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Callable

import jinja2

from .. import __version__
from ..errors import EmitError
from .misra_record import markers
from .fixedpoint import WEIGHT_FRAC
from .plan import FixedPointPlan

__all__ = ["TARGETS", "TARGET_TEMPLATES", "template_dir", "jinja_env", "c_ulong",
           "context_for", "render_plan"]

TARGETS = ("dsp", "host")
# what each target renders: (template, output file) — the one declared list
TARGET_TEMPLATES = {
    "dsp": (("controller.h.j2", "{name}.h"), ("controller_fixed.c.j2", "{name}.c")),
    "host": (("controller.h.j2", "{name}.h"), ("controller_double.c.j2", "{name}.c")),
}
_TITLES = {"dsp": "fixed-point DSP target", "host": "double-precision host reference"}


def template_dir() -> Path:
    """The templates folder: installed inside the package (``tpgen/templates``, from the
    wheel), or the source checkout's top-level ``templates/``."""
    pkg = Path(__file__).resolve().parents[1]            # tpgen/
    for d in (pkg / "templates", pkg.parent / "templates"):
        if (d / "controller_fixed.c.j2").is_file():
            return d
    raise FileNotFoundError("tpgen templates not found (broken installation)")


@lru_cache(maxsize=1)
def jinja_env() -> jinja2.Environment:
    """The Jinja2 environment of every generated file (strict undefined, no escaping):
    one per process, so it keeps the compiled templates (compiling the controller's
    takes ~40 ms, rendering a plan with them ~1 ms; the loader still reloads a
    template whose file changed). Nobody changes it after it is made."""
    return jinja2.Environment(loader=jinja2.FileSystemLoader(str(template_dir())),
                              undefined=jinja2.StrictUndefined, keep_trailing_newline=True,
                              autoescape=False)


def c_ulong(value: int, name: str = "value") -> str:
    """The C literal of an unsigned 32-bit macro constant: ``50000UL``.

    Parameters
    ----------
    value : int
        The constant, 0 .. 2^32 - 1.
    name : str
        What the constant is, for the message.

    Returns
    -------
    str
        The decimal value with the suffix ``UL``.

    Raises
    ------
    ValueError
        ``value`` is not an int in 0 .. 2^32 - 1.

    Notes
    -----
    ``unsigned long`` is at least 32 bits everywhere; ``unsigned int`` only 16 on
    TI C2000, MSP430 and AVR, where ``50000u`` is a 16-bit ``unsigned int`` and the
    user's ``50000u * 2`` wraps to 34464. The suffix is always ``UL``, whatever the
    value, so a macro's type does not change with the model (a sample time of 50 us
    and one of 100 us give the same type); the ``L`` is upper case (MISRA C:2012
    rule 7.3).
    """
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**32:
        raise ValueError(f"{name} must be an int in 0 .. 2^32 - 1 for an unsigned long "
                         f"constant, not {value!r}")
    return f"{value}UL"


def context_for(plan: FixedPointPlan, target: str, model_sha256: str) -> dict:
    """The template context: the plan's numbers (:meth:`FixedPointPlan.to_dict`) plus
    the constant block's macro names, the weight tables' layout, the primitives the step
    calls, names and provenance."""
    p = plan.to_dict()
    fixed = target == "dsp"
    ts = p["sample_time"]
    ctx = dict(p)
    macros: list[dict] = []
    word = _constant_words(p["name"].upper(), macros)
    names = [i["name"] for i in p["inputs"]]
    k_G = [word(f"G_{names[j].upper()}", at) if at >= 0 else "" for j, at in
           enumerate(p["G_at"])]
    k_E = [[word(f"E{r}_{names[j].upper()}", at) if at >= 0 else "" for j, at in
            enumerate(row)] for r, row in enumerate(p["E_at"])]
    luts = [_lut_context(t, word) for t in p["luts"]]
    ctx["host_cols"] = _pad_host_lines(luts)
    macros.sort(key=lambda m: (m["value"], m["name"]))
    ctx["luts"] = luts
    ctx["lut"] = luts[0]                       # the one table of a 1-parameter model
    ctx["k_macros"] = macros
    ctx["k_G"], ctx["k_E"] = k_G, k_E
    ctx.update(_blend_context(p))
    ctx["unused_inputs"] = _unused_inputs(p, ctx["blend_terms"])
    ctx["uses"] = _primitives_used(p, ctx["blend_terms"], plan.integral is not None)
    ctx["integral"] = p.get("integral")
    ctx["observer"] = None      # the fixed-point observer (tpgen.codegen.observer_render)
    ctx["misra"] = markers()
    # the header's API macros the .c reads itself; the others are for the integrator
    # (deviation D1, rule 2.5)
    ctx["c_reads"] = {"NV": not fixed, "NLAW": not fixed}
    ctx["n_measured"] = plan.n_measured
    ctx["xin"] = "v" if plan.integral is not None else "x"   # the double law's inputs
    ctx["law_n"] = p["name"].upper() + ("_NLAW" if plan.integral is not None else "_NX")
    ctx.update({
        "name": p["name"], "NAME": p["name"].upper(), "target": target,
        "target_title": _TITLES[target], "fixed": fixed,
        "generator_version": __version__, "model_sha256": model_sha256,
        "sample_time_s": ts, "sample_rate_hz": f"{1.0 / ts:g}",
        # an unsigned long literal: a time in ns overflows a 16-bit unsigned int
        "sample_time_ns": c_ulong(int(round(ts * 1e9)), "sample_time_ns"),
        "u_max": p["u_max"],
        "signals": _signals(p, fixed), "word_t": "int32_t" if fixed else "double",
        "input_word_bits": p["inputs"][0]["word_bits"],
        # the input words' saturation limits and the weights' ONE, as the plan has them
        "word_sat_min": p["inputs"][0]["sat_min"], "word_sat_max": p["inputs"][0]["sat_max"],
        "weight_one": 1 << WEIGHT_FRAC,
    })
    return ctx


def _signals(p: dict, fixed: bool) -> list[dict]:
    """The header's signal table: per input and for u its unit, Q format and range
    (the dsp target: the words' range; the host: the declared range)."""
    signals = []
    for i in p["inputs"]:
        signals.append({"cname": i["name"], "unit": i["unit"],
                        "q": f"Q{31 - i['frac_bits']}.{i['frac_bits']}",
                        "min": i["min"] if fixed else i["declared_min"],
                        "max": i["max"] if fixed else i["declared_max"],
                        "declared": fixed, "declared_min": i["declared_min"],
                        "declared_max": i["declared_max"]})
    o = p["output"]
    signals.append({"cname": "u (return)", "unit": o["unit"],
                    "q": f"Q{31 - o['frac_bits']}.{o['frac_bits']}", "min": o["min"],
                    "max": o["max"], "declared": False})
    return signals


def _constant_words(NAME: str, macros: list[dict]) -> Callable[..., str]:
    """``word(label, at, note="")``: the macro ``<NAME>_K_<label>`` of the constant
    block's word ``at`` (the plan placed it), recorded in ``macros``; returns its name."""
    def word(label: str, at: int, note: str = "") -> str:
        macros.append({"name": f"{NAME}_K_{label}", "value": at, "note": note})
        return f"{NAME}_K_{label}"
    return word


def _lut_context(t: dict, word: Callable[..., str]) -> dict:
    """One weight table's context: the plan's table with the macros of its constants
    (``k_mul``, ``k_add``, per side ``k_side``) and, for the host target, each side's
    rows and per row the lines (α, β). A constant weight has no table (``rows`` 0)."""
    if not t["sides"]:
        return dict(t, rows=0)
    sfx = t["suffix"].upper()
    sides = []
    rows_from = None
    for sd in t["sides"]:
        tag = "" if len(t["sides"]) == 1 else ("_POS" if sd["sign"] > 0 else "_NEG")
        first = sd["offset"] + sd["idx_first"] * t["row_words"]
        if len(t["sides"]) == 1 and sd["offset"] == 0:
            sides.append("")       # the index is the word: no macro, no "+ 0" (rule 2.2)
            rows_from = first
            continue
        sides.append(word(f"LUT{sfx}{tag}", sd["offset"],
                          f"cell idx at word this + idx"
                          f"{' * ' + str(t['row_words']) if t['row_words'] > 1 else ''}"
                          f" (rows from word {first})"))
    host_side = [{"first": sd["first"], "last": sd["first"] + sd["idx_last"]
                  - sd["idx_first"]} for sd in t["sides"]]
    host_lines = [[row[2 + 2 * i:4 + 2 * i] for i in range(t["cols"])]
                  for row in t["float_table"]]
    return dict(t, k_mul=word(f"POS_MUL{sfx}", t["mul_at"]),
                k_add=word(f"POS_ADD{sfx}", t["add_at"]), k_side=sides,
                rows_from=rows_from, wide_at=[(2 * i, 2 * i + 1) for i in range(t["cols"])],
                host_side=host_side, host_lines=host_lines)


def _pad_host_lines(luts: list[dict]) -> int:
    """The host tables' common column count; every table's rows padded to it with
    (0, 0) lines (one array type for every table)."""
    host_cols = max([t["cols"] for t in luts if t["sides"]], default=1)
    for t in luts:
        for lines in t.get("host_lines", ()):
            lines.extend([[0.0, 0.0]] * (host_cols - len(lines)))
    return host_cols


def _blend_context(p: dict) -> dict:
    """The blend: the law's terms with a blended gain, the vertices that enter one, and
    each vertex's weight (its name, and its C expression for N parameters)."""
    one_d = len(p["luts"]) == 1
    return {"blend_terms": [j for j in p["law_terms"] if p["blend"][j]],
            "blend_vertices": sorted({r for rs in p["blend"] for r in rs}),
            "vertex_weight": [f"w{r}" if one_d else f"v{r}"
                              for r in range(p["n_vertices"] - 1)],
            "vertex_weight_expr": [_product_weight(p["name"], ix) for ix in
                                   p["vertex_index"][:p["n_vertices"] - 1]]}


def _unused_inputs(p: dict, blend_terms: list[int]) -> list[int]:
    """The inputs the fixed-point step reads nowhere (every gain of the state quantised
    to 0, and no weight table over it): the template consumes them with (void), or the
    -Werror build stops at an unused variable."""
    read = set(p["law_terms"])
    if blend_terms:
        read |= {j for t, j in zip(p["luts"], p["sched"]) if t["sides"]}
    return [j for j in range(p["nx"]) if j not in read]


def _primitives_used(p: dict, blend_terms: list[int], integral: bool) -> dict:
    """The primitives the step calls (clang warns of an unused static inline function),
    and ``hi32``: the high word of an int64 (no signed shift) for the rounding of u
    with floor ("always"), or only in the portable bodies of the high-word multiplies
    ("portable")."""
    tabled = [t for t in p["luts"] if t["sides"]] if blend_terms else []
    u = {"mull": bool(p["law_terms"]) or integral,
         "mlal": len(p["law_terms"]) > 1, "mmul": len(p["luts"]) > 1,
         "mmlar": bool(blend_terms) or any(t["row_format"] == "wide32" for t in tabled),
         "mmla": bool(tabled), "clz": bool(tabled),
         "lerp16": any(t["row_format"] == "packed16" for t in tabled)}
    u["hi32"] = ("always" if not p["rnd32"] else
                 "portable" if u["mmul"] or u["mmlar"] or u["mmla"] else None)
    return u


def _product_weight(name: str, index) -> str:
    """The C expression of vertex (i_1, …, i_N)'s weight in Q30: w0[i_1], then per
    further parameter the rounded high word of the product times 4 (Q30 · Q30 → Q28)."""
    expr = f"w0[{index[0]}]"
    for n, i in enumerate(index[1:], 1):
        expr = f"{name}_mmul({expr}, w{n}[{i}]) * 4"
    return expr


def render_plan(plan: FixedPointPlan, target: str, model_sha256: str) -> dict:
    """Render ``<name>.h`` and ``<name>.c`` of any fixed-point plan."""
    if target not in TARGETS:
        raise EmitError("--target", f"unknown target {target!r}; expected one of "
                        f"{', '.join(TARGETS)}")
    env = jinja_env()
    ctx = context_for(plan, target, model_sha256)
    return {out.format(name=plan.name): env.get_template(tpl).render(ctx).encode()
            for tpl, out in TARGET_TEMPLATES[target]}
