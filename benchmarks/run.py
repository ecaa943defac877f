"""Benchmarks: prints the figures quoted in the README (not a test; nothing is asserted).

Usage: python benchmarks/run.py [CASE ...]     (default: every case)

Each case runs in its own Python process, so the peak resident memory it reports
(ru_maxrss) is that case's alone; "baseline" is the same process before the work
(Python + numpy + scipy imported).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _best(fn, repeat=5):
    best = float("inf")
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


# -- cases ------------------------------------------------------------------------------

def case_transform_preset():
    from tpgen.model.config import load_config
    from tpgen.model.servo import servo_lpv
    from tpgen.tp.transform import transform
    cfg = load_config()
    S = servo_lpv(cfg.servo)
    base = _rss_mb()
    t, m = _best(lambda: transform(S, [cfg.tp.domain], [cfg.tp.points], hull="cno"))
    return {"what": "TP transform of the preset (1370 points, cno hull, error figure)",
            "seconds": t, "ranks": list(m.ranks), "baseline_mb": base, "peak_mb": _rss_mb()}


def _two_param():
    import numpy as np
    rng = np.random.default_rng(0)
    C = rng.standard_normal((6, 4, 5))

    def S(P):
        p1, p2 = P[:, 0, None, None], P[:, 1, None, None]
        return (C[0] + p1 * C[1] + np.sin(p2) * C[2] + p1 * p2 * C[3]
                + np.cos(p1) * np.exp(-p2 * p2) * C[4] + 1.0 / (1.0 + p1 * p1) * C[5])
    S.vectorized = True
    return S


def case_transform_2param():
    from tpgen.tp.transform import transform
    S = _two_param()
    base = _rss_mb()
    t, m = _best(lambda: transform(S, [(-2.0, 2.0), (-1.0, 1.5)], [101, 101], hull="cno"))
    return {"what": "2-parameter 101 x 101 grid, 4 x 5 system, vectorised S",
            "seconds": t, "ranks": list(m.ranks), "tp_error_max": m.error["max"],
            "baseline_mb": base, "peak_mb": _rss_mb()}


def case_transform_2param_pointwise():
    import numpy as np
    from tpgen.tp.transform import transform
    Sv = _two_param()

    def S(p):
        return Sv(np.asarray(p)[None, :])[0]
    base = _rss_mb()
    t, m = _best(lambda: transform(S, [(-2.0, 2.0), (-1.0, 1.5)], [101, 101], hull="cno"),
                 repeat=2)
    return {"what": "the same with a per-point callable (Python loop)", "seconds": t,
            "ranks": list(m.ranks), "baseline_mb": base, "peak_mb": _rss_mb()}


def case_transform_4param():
    import numpy as np
    from tpgen.tp.transform import transform
    rng = np.random.default_rng(1)
    C = rng.standard_normal((8, 4, 5))
    term_of = rng.integers(0, 8, size=(4, 5))          # one term, <= 2 parameters, each
    mask = [term_of == k for k in range(8)]

    def S(P):
        p = [P[:, n, None, None] for n in range(4)]
        terms = [np.ones_like(p[0]), np.sin(p[0]) * p[1], p[1] ** 2, np.cos(p[2]) * p[3],
                 p[0] * np.exp(-p[2] ** 2), p[3] ** 3, 1.0 / (2.0 + p[1] * p[3]), p[2]]
        return sum(t * (C[k] * mask[k]) for k, t in enumerate(terms))
    S.vectorized = True
    base = _rss_mb()
    t, m = _best(lambda: transform(S, [(-1, 1), (-1, 1), (-1, 1), (-1, 1)],
                                   [81, 81, 21, 21], hull="cno"), repeat=2)
    return {"what": "4-parameter 81 x 81 x 21 x 21 grid, 4 x 5 system, each element on "
                    "<= 2 parameters (dependencies probed)",
            "seconds": t, "ranks": list(m.ranks), "evaluations": m.evaluations,
            "full_grid_points": 81 * 81 * 21 * 21, "baseline_mb": base, "peak_mb": _rss_mb()}


def _pend2():
    import importlib.util
    spec = importlib.util.spec_from_file_location("pend2", ROOT / "examples" / "pend2.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _pend2_case(form: str):
    from tpgen.tp.transform import transform
    p2 = _pend2()
    S = p2.S_point if form == "point" else p2.S_batch
    base = _rss_mb()
    t, m = _best(lambda: transform(S, p2.DOMAIN, p2.GRID, keep=p2.KEEP, hull="cno"),
                 repeat=3)
    return {"what": f"TPtool's pend2 (6 x 7 on 4 parameters, 81 x 81 x 21 x 21, ranks "
                    f"(5, 5, 2, 2), cno hull, error figure), S {'per point' if form == 'point' else 'vectorised'}"
                    f" (target {'1' if form == 'point' else '0.5'} s)",
            "seconds": t, "ranks": list(m.ranks), "evaluations": m.evaluations,
            "baseline_mb": base, "peak_mb": _rss_mb()}


def case_transform_pend2_point():
    return _pend2_case("point")


def case_transform_pend2_vectorised():
    return _pend2_case("batch")


def case_lut():
    from tpgen.model.config import load_config
    from tpgen.pipeline import design_servo, plan_servo
    p = plan_servo(design_servo(load_config()))
    return {"what": "weight lookup table of the preset", "entries": p.lut.entries,
            "bytes": p.lut.bytes, "max_weight_error": p.lut.max_weight_error,
            "weight_tol": p.lut.weight_tol, "row_format": p.lut.row_format,
            "constant_block_bytes": 4 * len(p.block), "du_bound_V": p.du_bound}


def case_sil():
    from tpgen.model.config import load_config
    from tpgen.pipeline import design_servo, emit_servo
    from tpgen.verify.build import load_module
    from tpgen.verify.sil import run_sil
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["TPGEN_CACHE_DIR"] = tmp
        d = Path(tmp) / "m"
        emit_servo(design_servo(load_config()), "dsp", d)
        load_module(d)                                   # build once, not timed
        t = time.perf_counter()
        r = run_sil(d, case="nm-tp", duration=1.0, plant="python")
        total = time.perf_counter() - t
    return {"what": "tpgen sil, 1 s of plant time at 20 kHz (Python RK4 plant)",
            "closed_loop_seconds": r.wall_s, "total_seconds_with_references": total,
            "realtime_factor": 1.0 / total, "mismatches": r.mismatches}


def _module(tmp):
    from tpgen.model.config import load_config
    from tpgen.pipeline import design_servo, emit_servo
    os.environ["TPGEN_CACHE_DIR"] = tmp
    d = Path(tmp) / "dc_servo"
    emit_servo(design_servo(load_config()), "dsp", d)
    return d


def case_sil_compiled():
    from tpgen.verify.sil import run_sil
    with tempfile.TemporaryDirectory() as tmp:
        d = _module(tmp)
        run_sil(d, case="nm-tp", duration=0.01, plant="compiled")      # build, not timed
        t = time.perf_counter()
        r = run_sil(d, case="nm-tp", duration=1.0, plant="compiled")
        total = time.perf_counter() - t
    return {"what": "tpgen sil, 1 s at 20 kHz, compiled plant (closed loop in C)",
            "closed_loop_seconds": r.wall_s, "realtime_factor_loop": 1.0 / r.wall_s,
            "total_seconds_with_python_references": total}


def case_sweep():
    from tpgen.verify.sil import run_sweep
    with tempfile.TemporaryDirectory() as tmp:
        d = _module(tmp)
        run_sweep(d, 1, duration=0.01)                                   # build, not timed
        t = time.perf_counter()
        r = run_sweep(d, 1000, duration=1.0)
        total = time.perf_counter() - t
    return {"what": "tpgen sil --sweep 1000, 1 s each (C loop + host loop + bit-exact check)",
            "seconds": total, "all_converged": r.all_converged, "mismatches": r.mismatches,
            "worst_abs_dtheta": r.worst_dtheta}


def case_target():
    from tpgen.target import target_cost as tc
    from tpgen.target.pil_loop import firmware_for, target_cost
    with tempfile.TemporaryDirectory() as tmp:
        d = _module(tmp)
        c = target_cost(d)
        img = firmware_for(d, Path(tmp) / "fw")
        flags = tc.TARGET_CFLAGS                  # the portable C99 path, same core flags
        tc.TARGET_CFLAGS = flags + ("-DDC_SERVO_PORTABLE_C",)
        try:
            p = target_cost(d)
        finally:
            tc.TARGET_CFLAGS = flags
    ips, pps = c["instructions_per_step"], p["instructions_per_step"]
    return {"what": "dc_servo_step on the Cortex-M4 (unicorn, -O2 -mthumb, DSP path)",
            "instructions_min": ips["min"], "instructions_mean": ips["mean"],
            "instructions_max": ips["max"], "inputs": ips["n"],
            "step_code_bytes": c["step_bytes"], "stack_bytes": c["stack_bytes"],
            "portable_instructions_max": pps["max"],
            "portable_mismatches": p["mismatches_vs_bit_exact"],
            "firmware_flash_bytes": img.flash_bytes, "firmware_ram_bytes": img.ram_bytes}


def case_pil():
    from tpgen.target.pil_loop import run_pil
    with tempfile.TemporaryDirectory() as tmp:
        d = _module(tmp)
        run_pil(d, duration=0.01)                                        # build, not timed
        r = run_pil(d, duration=0.5)
    return {"what": "tpgen pil, NM-TP 0.5 s (10 000 frames through qemu mps2-an386)",
            "steps_per_second": r["steps_per_second"], "mismatches": r["mismatches"],
            "wall_seconds": r["wall_s"]}


def _lmi_preset():
    import copy
    from tpgen.model.config import PRESETS, config_from_dict
    raw = copy.deepcopy(PRESETS["dc-servo"])
    del raw["control"]["poles"]
    raw["control"].update(method="lmi", decay_rate=0.5, input_bound=22.0, initial_radius=0.1)
    return config_from_dict(raw)


def case_lmi_servo():
    from tpgen.control import lmi
    from tpgen.pipeline import _transform
    cfg = _lmi_preset()
    m = _transform(cfg, "cno")
    t0 = time.perf_counter()
    lmi.lmi_design(m.vertices, cfg.control.lmi)          # cvxpy imported here
    first = time.perf_counter() - t0
    t, _ = _best(lambda: lmi.lmi_design(m.vertices, cfg.control.lmi), repeat=3)
    return {"what": "LMI design of the preset (decay 0.5, |u| <= 22 for |x0| <= 0.1; model,"
                    " compile, solve, verify)", "first_call_s": first, "seconds": t,
            "target_s": 1.0}


def case_lmi_10_vertices():
    from tests.conftest import ten_vertex_model
    from tpgen.control import lmi
    V = ten_vertex_model()
    t, _ = _best(lambda: lmi.lmi_design(V, lmi.LMISpec(decay_rate=0.1)), repeat=3)
    return {"what": "LMI design, 10 vertices, 4 states, decay 0.1", "seconds": t,
            "target_s": 10.0}


def case_certificate():
    from tpgen.model.config import load_config
    from tpgen.pipeline import certify_servo, design_servo
    d = design_servo(load_config())
    dl = design_servo(_lmi_preset())
    t1, c1 = _best(lambda: certify_servo(d), repeat=3)
    t2, c2 = _best(lambda: certify_servo(dl), repeat=3)
    return {"what": "certificate of the preset (place: not certified, solver-free) and of "
                    "its LMI design (certified, continuous + sampled bisection)",
            "seconds_place": t1, "verdict_place": c1.verdict, "seconds_lmi": t2,
            "verdict_lmi": c2.verdict, "decay_rate_lmi": c2.decay_rate, "target_s": 0.5}


def case_design_cli():
    t, _ = _best(lambda: subprocess.run([sys.executable, "-m", "tpgen.cli", "design"],
                                        check=True, capture_output=True), repeat=5)
    t2, _ = _best(lambda: subprocess.run(
        [sys.executable, "-m", "tpgen.cli", "design", str(ROOT / "examples" /
                                                            "dc_servo_lmi.toml")],
        check=True, capture_output=True), repeat=3)
    return {"what": "`tpgen design` on the preset, whole process (imports, transform, "
                    "placement, certificate)", "seconds": t, "target_s": 1.0,
            "seconds_lmi_example": t2}


def case_sweep_parallel():
    """10^4 runs of 1 s: in this process (jobs 1) and in 2 worker processes (jobs 2),
    worker start-up included; the two reports must be equal but for the timing. The CPU
    seconds (this process and its reaped workers) do not depend on what else the
    machine runs: their ratio is the parallel overhead, 2 / ratio the speed-up on two
    idle cores."""
    from tpgen.verify.sil import run_sweep
    runs = int(os.environ.get("TPGEN_BENCH_SWEEP_RUNS", "10000"))

    def cpu():
        s, c = (resource.getrusage(w) for w in (resource.RUSAGE_SELF,
                                                resource.RUSAGE_CHILDREN))
        return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        d = _module(tmp)
        run_sweep(d, 1, duration=0.01, jobs=1)                          # build, not timed
        t, c = time.perf_counter(), cpu()
        r1 = run_sweep(d, runs, duration=1.0, jobs=1)
        t1, c1 = time.perf_counter() - t, cpu() - c
        t, c = time.perf_counter(), cpu()
        r2 = run_sweep(d, runs, duration=1.0, jobs=2)
        t2, c2 = time.perf_counter() - t, cpu() - c
    how = ("wall_s", "backend", "workers")
    same = ({k: v for k, v in r1.summary().items() if k not in how}
            == {k: v for k, v in r2.summary().items() if k not in how})
    return {"what": f"tpgen sil --sweep {runs}, 1 s each, --jobs 1 and --jobs 2 "
                    f"({os.cpu_count()} cores)",
            "seconds_jobs_1": t1, "seconds_jobs_2": t2, "speed_up": t1 / t2,
            "target_speed_up": 1.8, "cpu_seconds_jobs_1": c1, "cpu_seconds_jobs_2": c2,
            "speed_up_on_idle_cores": 2 * c1 / c2, "load_average_before": load0,
            "load_average_after": os.getloadavg()[0], "same_report": same,
            "all_converged": r2.all_converged, "mismatches": r2.mismatches}


# -- whole commands (issue 21, item 2) ------------------------------------------------
#: (name, argv after `tpgen`, baseline seconds, target seconds). Baselines: `time` of the
#: whole process on the 2-core machine, quiet, warm cache, 2026-12-24, before the
#: compiled sampled loop (Python RK4; each case simulated up to twice per emit).
#: "{module}" is the dc_servo module the bench emits first (untimed); the refined grids
#: are examples/dc_servo.toml and examples/my_motor_tuned.toml (an LMI design, certified;
#: examples/my_motor.toml's own sampled loop is unstable and emit refuses it).
COMMANDS = (
    ("design (preset)", ["design"], 2.0, 0.6),
    ("emit --target dsp (preset)", ["emit", "--target", "dsp", "-o", "{tmp}/e1",
                                    "--force"], 2.6, 1.0),
    ("emit examples/dc_servo.toml", ["emit", "examples/dc_servo.toml", "--target", "dsp",
                                     "-o", "{tmp}/e2", "--force"], 4.4, 2.0),
    ("emit examples/my_motor_tuned.toml", ["emit", "examples/my_motor_tuned.toml",
                                           "--target", "dsp", "-o", "{tmp}/e3", "--force"],
     None, 2.0),
    ("sil --duration 8", ["sil", "{module}", "--duration", "8"], 1.6, 1.0),
)
BASELINE_DATE = "2026-12-24"


def _command_times(argv: list[str], repeat: int = 5) -> tuple[float, float, int]:
    """(best wall seconds, best CPU seconds of the child, exit status) over ``repeat``
    runs of ``python -m tpgen.cli argv`` after one untimed run (the warm cache)."""
    cmd = [sys.executable, "-m", "tpgen.cli", *argv]
    rc = subprocess.run(cmd, capture_output=True, cwd=ROOT).returncode
    wall, cpu = float("inf"), float("inf")
    for _ in range(repeat):
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        subprocess.run(cmd, capture_output=True, cwd=ROOT)
        wall = min(wall, time.perf_counter() - t)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = min(cpu, r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime)
    return wall, cpu, rc


def case_commands():
    """Each command of :data:`COMMANDS`, whole process, best of 5, warm cache: the
    figure, its ratio to the baseline and the target. The CPU seconds depend far less
    on what else the machine runs than the wall time (on a loaded machine compare
    those)."""
    out = {"what": f"whole commands, best of 5, warm cache (baselines of {BASELINE_DATE}, "
                   f"{os.cpu_count()} cores)", "load_average_before": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as tmp:
        module = f"{tmp}/sil_module"
        subprocess.run([sys.executable, "-m", "tpgen.cli", "emit", "examples/dc_servo.toml",
                        "--target", "dsp", "-o", module, "--force"], check=True,
                       capture_output=True, cwd=ROOT)
        for name, argv, base, target in COMMANDS:
            args = [a.format(tmp=tmp, module=module) for a in argv]
            wall, cpu, rc = _command_times(args)
            ratio = "no baseline" if base is None else f"{wall / base:.2f} x {base:g} s"
            met = "met" if wall <= target else "not met"
            out[name] = (f"{wall:.3f} s (cpu {cpu:.3f} s, exit {rc}); {ratio}; "
                         f"target {target:g} s: {met}")
    out["load_average_after"] = os.getloadavg()[0]
    return out


def _measurement_csv(path: Path, kind: str) -> int:
    """A measurement file 100 bytes under MAX_DATA_BYTES (64 MiB), written 100 000 rows
    at a time: a 4 kHz open-loop run (transient) or constant-velocity rows (steady).
    Returns its rows."""
    import numpy as np
    from tpgen.model.identify import MAX_DATA_BYTES
    rng = np.random.default_rng(0)
    size, rows, k = 0, 0, 0
    with open(path, "wb") as fh:
        head = ("time,voltage,velocity,current\n" if kind == "transient"
                else "velocity,torque\n").encode()
        fh.write(head)
        size = len(head)
        while True:
            if kind == "transient":
                t = (k + np.arange(100_000)) / 4000.0
                u = 0.4 + 4 * np.sin(2 * np.pi * t)
                cols = (t, u, 0.3 * np.sin(2 * np.pi * t - 0.5), u * 0.1)
            else:
                w = rng.uniform(0.5, 200, 100_000) * rng.choice([-1, 1], 100_000)
                cols = (w, np.sign(w) * 0.05 + 1e-4 * w + rng.normal(0, 1e-3, w.size))
            k += 100_000
            for line in zip(*cols):
                b = (",".join(f"{v:.6f}" for v in line) + "\n").encode()
                if size + len(b) > MAX_DATA_BYTES - 100:
                    return rows
                fh.write(b)
                size += len(b)
                rows += 1


def case_identify_read():
    """Reading a 64 MiB transient CSV (1.66 M samples) with read_transient: the
    vectorised parse, then the same file with a comment line after the header (the
    exact csv reader, row by row); and the refusal of a 64 MiB steady-state file
    (3.2 M rows, over MAX_RUNS). Peak memory is of this case's process."""
    from tpgen.model.identify import DataError, read_steady_state, read_transient
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "run.csv"
        rows = _measurement_csv(p, "transient")
        base = _rss_mb()
        t, _ = _best(lambda: read_transient(p), repeat=3)
        fast_peak = _rss_mb()
        text = p.read_bytes()
        cut = text.index(b"\n") + 1
        p.write_bytes(text[:cut] + b"# a comment between the rows\n" + text[cut:])
        del text
        t_exact, _ = _best(lambda: read_transient(p), repeat=1)
        exact_peak = _rss_mb()
        s = Path(tmp) / "runs.csv"
        runs = _measurement_csv(s, "steady")
        t0 = time.perf_counter()
        try:
            read_steady_state(s)
            refused = "not refused"
        except DataError as exc:
            refused = exc.message[:60]
        t_refuse = time.perf_counter() - t0
    return {"what": "identify: reading a 64 MiB measurement file", "rows": rows,
            "seconds_vectorised": t, "peak_mb_vectorised": fast_peak, "baseline_mb": base,
            "seconds_exact_reader": t_exact, "peak_mb_exact_reader": exact_peak,
            "steady_rows": runs, "steady_refusal": refused,
            "seconds_steady_refusal": t_refuse}


CASES = {n[5:]: f for n, f in dict(globals()).items() if n.startswith("case_")}


def main(argv):
    if len(argv) == 2 and argv[0] == "--child":
        print(json.dumps(CASES[argv[1]]()))
        return 0
    names = argv or list(CASES)
    for n in names:
        r = subprocess.run([sys.executable, __file__, "--child", n], capture_output=True,
                           text=True)
        if r.returncode != 0:
            print(f"{n}: FAILED\n{r.stderr}")
            continue
        res = json.loads(r.stdout.strip().splitlines()[-1])
        print(f"{n}: {res.pop('what')}")
        for k, v in res.items():
            print(f"    {k:<34} {v:.4g}" if isinstance(v, float) else f"    {k:<34} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
