"""Emit stage: render the Jinja2 templates from the fixed-point plan, write the module.

Outputs ``DIR/<name>.h``, ``DIR/<name>.c`` and ``DIR/manifest.json`` (the one JSON
context every number in the generated files comes from, plus the file hashes). Writes
are atomic: everything is rendered in memory, staged in temporary files in ``DIR`` and
renamed into place only when all staged; files that tpgen did not write are never
overwritten unless ``force``. The same input always gives byte-identical files.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import jinja2

from .. import __version__
from ..errors import EmitError, OutputError
from ..util import publish_files
from .manifest import read_manifest, seal, seal_ok
from .misra_record import markers, misra_record
from .fixedpoint import WEIGHT_FRAC, FixedPointPlan, plan_servo
from ..control.design import Designed
from ..model.config import Config

__all__ = ["TARGETS", "TARGET_TEMPLATES", "EmitResult", "template_dir", "jinja_env", "render", "render_plan", "emit_files",
           "emit_servo", "c_ulong",
           "manifest_for", "manifest_for_plan"]

TARGETS = ("dsp", "host")
# what each target renders: (template, output file) — the one declared list
TARGET_TEMPLATES = {
    "dsp": (("controller.h.j2", "{name}.h"), ("controller_fixed.c.j2", "{name}.c")),
    "host": (("controller.h.j2", "{name}.h"), ("controller_double.c.j2", "{name}.c")),
}
_TITLES = {"dsp": "fixed-point DSP target", "host": "double-precision host reference"}


@dataclass
class EmitResult:
    out_dir: Path
    files: dict          # file name → sha256
    manifest: dict


def template_dir() -> Path:
    """The templates folder: installed inside the package (``tpgen/templates``, from the
    wheel), or the source checkout's top-level ``templates/``."""
    pkg = Path(__file__).resolve().parents[1]            # tpgen/
    for d in (pkg / "templates", pkg.parent / "templates"):
        if (d / "controller_fixed.c.j2").is_file():
            return d
    raise FileNotFoundError("tpgen templates not found (broken installation)")


def jinja_env() -> jinja2.Environment:
    """The Jinja2 environment of every generated file (strict undefined, no escaping)."""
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


def render(cfg: Config, plan: FixedPointPlan, target: str) -> dict:
    """Render ``<name>.h`` and ``<name>.c`` of a servo config: file name → bytes."""
    return render_plan(plan, target, cfg.sha256())


def emit_servo(d: Designed, target: str, out_dir: str | os.PathLike[str], *,
               force: bool = False, plan: FixedPointPlan | None = None,
               certificate: dict | None = None,
               warnings: list[str] | None = None,
               plant_check: dict | None = None) -> EmitResult:
    """Plan (unless ``plan`` is given), render and write the controller module of a
    designed servo (:class:`tpgen.control.design.Designed`) for ``target``.

    The manifest records the design itself (``tp_model``: vertices, grid and weights;
    ``controller``: the vertex gains), so verification reads the law the module
    implements instead of designing again; ``certificate`` (a
    :meth:`tpgen.control.certify.Certificate.summary`) is recorded too, and the design
    quality ``warnings`` (:mod:`tpgen.control.quality`) when there are any, and the
    frozen plant loop ``plant_check`` (:meth:`tpgen.control.plantloop.PlantCheck.to_dict`,
    with ``override`` when it was emitted unstable) when given.
    """
    plan = plan_servo(d) if plan is None else plan
    files = render(d.cfg, plan, target)
    manifest = manifest_for(d.cfg, plan, target, files)
    manifest["tp_model"] = d.model.to_dict()
    manifest["controller"] = d.ctrl.to_dict()
    if certificate is not None:
        manifest["certificate"] = certificate
    if plant_check is not None:
        manifest["plant_check"] = plant_check
    if warnings:                  # only when there are some: clean modules as before
        manifest["warnings"] = list(warnings)
    return emit_files(out_dir, files, manifest, force=force)


def render_plan(plan: FixedPointPlan, target: str, model_sha256: str) -> dict:
    """Render ``<name>.h`` and ``<name>.c`` of any fixed-point plan."""
    if target not in TARGETS:
        raise EmitError("--target", f"unknown target {target!r}; expected one of "
                        f"{', '.join(TARGETS)}")
    env = jinja_env()
    ctx = context_for(plan, target, model_sha256)
    return {out.format(name=plan.name): env.get_template(tpl).render(ctx).encode()
            for tpl, out in TARGET_TEMPLATES[target]}


def manifest_for(cfg: Config, plan: FixedPointPlan, target: str, files: dict) -> dict:
    """The manifest of a servo module (with the resolved config as ``model``)."""
    return manifest_for_plan(plan, target, files, cfg.sha256(), cfg.to_dict())


def manifest_for_plan(plan: FixedPointPlan, target: str, files: dict, model_sha256: str,
                      model: dict | None = None) -> dict:
    p = plan.to_dict()
    keys = ("name", "unit", "frac_bits", "word_bits", "min", "max")
    signals = [{k: i[k] for k in keys} | {"declared_min": i["declared_min"],
                                           "declared_max": i["declared_max"]}
               for i in p["inputs"]]
    extra = {}
    if plan.integral is not None:            # x[] is the measured state; r[] and z apart
        ref = dict(signals[plan.integral.error_of])
        ref["name"] = f"{ref['name']}_ref"
        extra = {"references": [ref], "integrator": signals[-1]}
    return extra | {
        "name": p["name"], "target": target, "generator": "tpgen",
        "generator_version": __version__, "model_sha256": model_sha256,
        "sample_time_s": p["sample_time"],
        "inputs": signals[:plan.n_measured],
        "output": {k: p["output"][k] for k in keys},
        "lut": plan.lut_summary(),
        "du_bound": p["du_bound"],
        "files": {n: hashlib.sha256(b).hexdigest() for n, b in sorted(files.items())},
        "misra": misra_record(files),
        "model": model,
        "plan": p,
    }


def _dumps(obj) -> bytes:
    return (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode()


def _tpgen_manifest(out_dir: Path) -> dict | None:
    """The manifest in out_dir if it is a tpgen manifest, else None."""
    m = read_manifest(out_dir)
    return m if m is not None and m.get("generator") == "tpgen" else None


def _owned(old: dict | None) -> dict:
    """The files a previous emit wrote (name → sha), from its manifest."""
    return {n: h for n, h in ((old or {}).get("files") or {}).items() if isinstance(h, str)}


def _other_model(old: dict, new: dict) -> bool:
    """Whether the module ``old`` is of another model than ``new``: another name, or
    the same name with another config hash (``model_sha256``, :meth:`Config.sha256`;
    two configs that share a ``name``). Ownership is the model, not its name."""
    if old.get("name") != new.get("name"):
        return True
    a, b = old.get("model_sha256"), new.get("model_sha256")
    return a is not None and b is not None and a != b


def _model_of(manifest: dict) -> str:
    """A model as a refusal names it: its name and the head of its config hash."""
    sha = manifest.get("model_sha256")
    return f"{manifest.get('name')!r}" + (f" (config sha256 {sha[:12]})"
                                          if isinstance(sha, str) else "")


def _check_ownership(out: Path, blobs: dict, manifest: dict) -> None:
    """Refuse (EmitError naming the file) to overwrite what tpgen did not write: a
    foreign or edited file, a hand-edited manifest, another model's or another target's
    module. Runs under the folder's lock (:func:`tpgen.util.publish_files`)."""
    old = _tpgen_manifest(out)
    mpath = out / "manifest.json"
    if old is not None:
        if seal_ok(old) is False:
            raise EmitError(str(mpath), "was edited by hand since tpgen wrote it; use "
                            "--force to overwrite")
        if _other_model(old, manifest):
            raise EmitError(str(out), f"holds the module of another model, "
                            f"{_model_of(old)}, not {_model_of(manifest)}; use "
                            "another -o or --force")
        if old.get("target") != manifest.get("target"):
            raise EmitError(str(out), f"holds the {old.get('target')} module of "
                            f"{old.get('name')!r}, not {manifest.get('target')}; use "
                            "another -o or --force")
    elif mpath.exists():
        raise EmitError(str(mpath), "exists and was not written by tpgen; use --force to "
                        "overwrite")
    owned = _owned(old)
    for name in sorted(blobs):
        path = out / name
        if name == "manifest.json" or not path.exists():
            continue
        if not path.is_file() or owned.get(name) != _sha_of(path):
            raise EmitError(str(path), "exists and was not written by tpgen (or was edited "
                            "since); use --force to overwrite")


def _sha_of(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def emit_files(out_dir: str | os.PathLike[str], files: dict, manifest: dict, *,
               force: bool = False) -> EmitResult:
    """Write the rendered files and the (sealed) manifest into ``out_dir``, all at once
    (:func:`tpgen.util.publish_files`: staged, fsynced, switched under a lock; a killed
    run is completed or undone by the next).

    With ``force``, what is in the way is overwritten, and the files of the module
    that was there and that this one does not write (another model's) are removed.

    Raises
    ------
    EmitError
        Without ``force``: a file in the way was not written by tpgen or was edited
        since, the manifest was edited by hand, or the folder holds another model's or
        another target's module. Always: the folder cannot be created or written.
    """
    out = Path(out_dir)
    if str(out_dir) == "":
        raise EmitError("-o", "the output folder is empty")
    manifest = seal(manifest)
    blobs = {n: files[n] for n in sorted(files)}
    blobs["manifest.json"] = _dumps(manifest)       # last: it makes the module valid
    try:
        publish_files(out, blobs,
                      check=None if force else lambda d: _check_ownership(d, blobs, manifest),
                      remove=lambda d: sorted(_owned(_tpgen_manifest(d))) if force else ())
    except OutputError as exc:
        if isinstance(exc, EmitError):
            raise
        raise EmitError(exc.key, exc.message) from None
    return EmitResult(out_dir=out, files=manifest["files"], manifest=manifest)


def render_harness(manifest: dict) -> bytes:
    """The stand-alone test harness for an emitted dsp module."""
    ctx = {"name": manifest["name"], "NAME": manifest["name"].upper(), "misra": markers(),
           "nx": len(manifest["inputs"]), "generator_version": __version__}
    return jinja_env().get_template("harness.c.j2").render(ctx).encode()
