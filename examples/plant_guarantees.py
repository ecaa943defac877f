"""What holds on the plant for every shipped example (issue 20): the README's table.

For each config: design, certificate, the plant gate (inclusion of the plant in the TP
polytope, the frozen plant loop under the module's own table gains), the module emitted
as `tpgen emit --target dsp` would (into a temporary folder), and a 30 s C loop on the
nonlinear plant (`tpgen sil --duration 30`: the regulation case, the step for an
integral module) judged by tpgen.verify.verdict, with the certificate's decay check on
a certified module.

    python examples/plant_guarantees.py            # prints the markdown table

tests/test_example_guarantees.py runs the same function on every example.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from tpgen.errors import InputError
from tpgen.model.config import load_config
from tpgen.pipeline import (certificate_record, certify_servo, design_servo, emit_servo,
                            plan_servo, plant_check, plant_gate, stability_gate)
from tpgen.verify.sil import run_sil

EXAMPLES = Path(__file__).resolve().parent
#: the shipped configs, and the preset (which the gate refuses)
CONFIGS = ("dc-servo", "dc_servo.toml", "dc_servo_integral.toml", "dc_servo_lmi.toml",
           "my_motor.toml", "my_motor_tuned.toml", "second_motor.toml", "small_servo.toml")
DURATION = 30.0


def example_row(config: str, duration: float = DURATION) -> dict:
    """The figures of one config (a file name in examples/ or a preset name)."""
    path = EXAMPLES / config
    cfg = load_config(str(path) if path.exists() else config)
    row = {"config": config, "grid": cfg.tp.grid}
    try:
        d = design_servo(cfg)
        cert = certify_servo(d)
        stability_gate(d, cert)
        plan = plan_servo(d)
        check = plant_check(d, plan)
        row |= {"inclusion": check.inclusion.holds,
                "plant_max_real_eig": check.continuous_max_real,
                "plant_max_abs_eig": check.sampled_max_abs}
        plant_gate(d, check)
    except InputError as exc:
        return row | {"emits": False, "refused": f"{exc.key}: {exc.message}"}
    rec = certificate_record(cert, check, d, plan)
    row |= {"emits": True, "certified": rec["verdict"] == "certified",
            "decay_rate": rec["decay_rate"], "floor": rec.get("floor")}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / cfg.name
        emit_servo(d, "dsp", out, plan=plan, certificate=rec, plant_check=check.to_dict())
        case = "step" if d.ctrl.integral else "nm-tp"
        res = run_sil(out, case=case, duration=duration)
    v = res.verdict
    row |= {"case": case, "verdict": v.verdict, "loop": str(v), "pass": res.passed,
            "mismatches": res.mismatches, "final_error": v.final_error,
            "measured_decay": (v.decay or {}).get("measured_rate")}
    return row


def _fmt(v, spec=".3g"):
    return "—" if v is None else format(v, spec)


def table(rows: list[dict]) -> str:
    """The README's markdown table."""
    out = ["| example | grid | inclusion | plant loop max Re λ [1/s] | certified α [1/s] | "
           "floor (V) | measured α on the plant [1/s] | 30 s C loop |",
           "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        inc = "—" if "inclusion" not in r else ("holds" if r["inclusion"] else "fails")
        if not r["emits"]:
            loop = "emit refuses (`" + r["refused"].split(":")[0] + "`)"
            out.append(f"| {r['config']} | {r['grid']} | {inc} | "
                       f"{_fmt(r.get('plant_max_real_eig'), '.4g')} | — | — | — | {loop} |")
            continue
        loop = f"{r['verdict']}, \\|e(T)\\| {r['final_error']:.2g} rad"
        out.append(f"| {r['config']} | {r['grid']} | {inc} | "
                   f"{r['plant_max_real_eig']:.4g} | "
                   f"{_fmt(r['decay_rate'], '.4g') if r['certified'] else 'not certified'} | "
                   f"{_fmt(r['floor'], '.2g') if r['certified'] else '—'} | "
                   f"{_fmt(r['measured_decay'], '.4g')} | {loop} |")
    return "\n".join(out)


def main(argv: list[str]) -> int:
    rows = [example_row(c) for c in (argv or CONFIGS)]
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
