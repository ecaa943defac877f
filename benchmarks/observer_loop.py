"""Measurements of issue 23 item 5, in float: the output-feedback loop (the nonlinear
plant read through the encoder and a 12-bit current ADC, the TP observer, the TP
controller on the estimate) against the full-state loop. Prints markdown tables (not a
test; nothing is asserted).

Usage: python benchmarks/observer_loop.py [--runs 200] [--duration 30] [--jobs 2]

For the preset on the refined grid (examples/dc_servo.toml) and the walk-through motor
(examples/my_motor_tuned.toml), with θ and i measured, an encoder of 2000 and of 500
counts per revolution and the ADC's full scale from
:func:`tpgen.control.output_feedback.resolved_sensors`, and each observer of
:data:`OBSERVERS` (its certificate printed):

(a) one run of ``--duration`` s from the config's x0, no noise (the ADC's quantisation
    only), judged on the true state by :func:`tpgen.verify.verdict.judge` as SIL judges
    (floors from the fixed-point plan's input words: the band is 1 % of |θ0| = 1 mrad),
    and again with the sensors' floors (band max(1 mrad, q_θ), θ's oscillation floor
    q_θ, i's one ADC code q_i); the θ error at the end and the settling time (into the
    second band), the swings of θ and i over the tail window, beside the full-state
    loop (:func:`tpgen.control.simulate.sampled_run`, case nm-tp);
(b) a sweep of ``--runs`` runs of ``--duration`` s: run i draws the plant's friction
    (±30 %) and inertia (±20 %) by :func:`tpgen.verify.sweep.perturbation` (seed 0, run
    i) and the current sensor's noise, σ = 1 % of the full scale, seeded i; the
    controller and the observer stay the nominal design's. A run converges when θ
    enters the one-count band and stays there with no oscillation of θ above one count
    (judged on θ alone: the noise moves ω and i, which the other two verdicts, also
    counted, take for a cycle).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from tpgen.codegen.fixedpoint import plan_servo  # noqa: E402
from tpgen.control.observer import certify_observer, design_observer  # noqa: E402
from tpgen.control.output_feedback import (resolved_sensors,  # noqa: E402
                                           run_output_feedback)
from tpgen.control.simulate import sampled_run  # noqa: E402
from tpgen.model.config import load_config  # noqa: E402
from tpgen.model.sensors import parse_sensors  # noqa: E402
from tpgen.pipeline import design_servo  # noqa: E402
from tpgen.verify.sweep import perturbation  # noqa: E402
from tpgen.verify.verdict import BAND_LSB, OSC_FLOOR_LSB, judge  # noqa: E402

CONFIGS = {"preset, refined grid": str(ROOT / "examples" / "dc_servo.toml"),
           "walk-through motor": str(ROOT / "examples" / "my_motor_tuned.toml")}
ENCODERS = (2000, 500)
#: name -> the [sensors] keys of the observer
OBSERVERS = {"LMI α = 1000 1/s": {"observer_decay_rate": 1000.0},
             "placed −9000, −10000, −11000": {"observer_poles": [-9000.0, -10000.0,
                                                                  -11000.0]},
             "placed −100, −200, −300": {"observer_poles": [-100.0, -200.0, -300.0]}}
SWEPT = ("LMI α = 1000 1/s", "placed −9000, −10000, −11000")
NOISE_OF_FULL_SCALE = 0.01
SWEEP_SEED = 0


@dataclasses.dataclass
class Case:
    """One config, encoder and observer: its design, sensors and judging floors."""

    d: object
    sensors: object
    obs: object
    cert: object
    lsb: list
    u_lsb: float


def make_case(path: str, cpr: int, observer: str, noise: bool = False) -> Case:
    d = design_servo(load_config(path))
    s = parse_sensors({"encoder_cpr": cpr, "adc_bits": 12, **OBSERVERS[observer]})
    s = resolved_sensors(dataclasses.replace(d.cfg, sensors=s))
    if noise:
        s = dataclasses.replace(s, current_noise=NOISE_OF_FULL_SCALE * s.current_full_scale)
    T = d.cfg.control.sample_time
    obs = design_observer(d.model, s, T)
    plan = plan_servo(d)
    return Case(d, s, obs, certify_observer(d.model, s.C, obs.L, T),
                [2.0 ** -i.frac_bits for i in plan.inputs[:3]],
                2.0 ** -plan.output.frac_bits)


def verdicts(c: Case, x, u) -> tuple:
    """(the verdict with SIL's floors, with the sensors' floors: θ's band and
    oscillation floor one encoder count, i's oscillation floor one ADC code, and on θ
    alone: θ's band and floor one count, ω and i not judged)."""
    T, u_max = c.d.cfg.control.sample_time, c.d.ctrl.u_max
    plain = judge(x, u, T, u_max=u_max, lsb=c.lsb, u_lsb=c.u_lsb)
    q = c.sensors.theta_quantum / BAND_LSB
    floors = [q, c.lsb[1], c.sensors.current_quantum / OSC_FLOOR_LSB]
    return (plain, judge(x, u, T, u_max=u_max, lsb=floors, u_lsb=c.u_lsb),
            judge(x, u, T, u_max=u_max, lsb=[q, np.inf, np.inf], u_lsb=c.u_lsb))


def _settle(v) -> str:
    return "—" if v.settling_time is None else f"{v.settling_time:.3g} s"


def _verdict(v) -> str:
    return v.verdict if v.passed else f"{v.verdict} ({v.reason})"


def one_run(name: str, path: str, cpr: int, observer: str, duration: float) -> str:
    """Table (a)'s row of one case."""
    c = make_case(path, cpr, observer)
    t0 = time.perf_counter()
    r = run_output_feedback(c.d, c.obs, c.sensors, duration=duration)
    wall = time.perf_counter() - t0
    plain, count, _ = verdicts(c, r.x, r.u[:-1])
    q = c.sensors.theta_quantum
    th = float(r.x[-1, 0])
    tail = r.x[int(0.8 * len(r.t)):]
    swing = f"{np.ptp(tail[:, 0]) / q:.2g} q, {np.ptp(tail[:, 2]) / c.sensors.current_quantum:.3g} q_i"
    est = r.estimation_error(since=0.8 * duration)["omega"]["max"]
    cert = ("none" if c.cert.kind == "none" else
            f"ρ {c.cert.rho:.6g}, {c.cert.decay_rate:.4g} 1/s")
    return (f"| {name} | {cpr} | {observer} | {cert} | {_verdict(plain)} | "
            f"{_verdict(count)} | {th * 1e3:.3g} mrad ({th / q:.3g} q) | "
            f"{swing} | {_settle(count)} | {est:.2g} rad/s | {wall:.2f} s |")


def full_state_row(name: str, path: str, duration: float) -> str:
    """The full-state loop's row: its verdict (SIL's floors), θ at the end, settling."""
    c = make_case(path, 2000, SWEPT[0])
    r = sampled_run(c.d, "nm-tp", duration=duration)
    plain = verdicts(c, r.x, r.u[:-1])[0]
    return (f"| {name} | {_verdict(plain)} | {r.x[-1, 0]:.3g} rad | "
            f"{_settle(plain)} (band {plain.band * 1e3:.3g} mrad) |")


def sweep_run(path: str, cpr: int, observer: str, duration: float, i: int) -> tuple:
    """Run i of a sweep: (the verdicts of :func:`verdicts`, |θ_end| / q, RMS of
    |ω − ω̂| over the tail window)."""
    c = _cached_case(path, cpr, observer)
    kf, kj = perturbation(SWEEP_SEED, i)
    sv = c.d.cfg.servo
    fr = dataclasses.replace(sv.friction, Fc=sv.friction.Fc * kf, Fs=sv.friction.Fs * kf,
                             Fv=sv.friction.Fv * kf)
    plant = dataclasses.replace(sv, motor=dataclasses.replace(sv.motor, J=sv.motor.J * kj),
                                friction=fr)
    r = run_output_feedback(c.d, c.obs, c.sensors, duration=duration, seed=i, plant=plant)
    v = [w.verdict for w in verdicts(c, r.x, r.u[:-1])]
    e = r.estimation_error(since=0.8 * duration)["omega"]["rms"]
    return (*v, abs(float(r.x[-1, 0])) / c.sensors.theta_quantum, e)


_CASES: dict = {}


def _cached_case(path: str, cpr: int, observer: str) -> Case:
    key = (path, cpr, observer)
    if key not in _CASES:
        _CASES[key] = make_case(path, cpr, observer, noise=True)
    return _CASES[key]


def sweep_row(pool, name: str, path: str, cpr: int, observer: str, runs: int,
              duration: float) -> str:
    t0 = time.perf_counter()
    out = list(pool.map(sweep_run, *zip(*[(path, cpr, observer, duration, i)
                                           for i in range(runs)]), chunksize=10))
    wall = time.perf_counter() - t0
    plain = collections.Counter(v[0] for v in out)
    floors = collections.Counter(v[1] for v in out)
    theta = collections.Counter(v[2] for v in out)
    worst, est = max(v[3] for v in out), max(v[4] for v in out)
    sigma = NOISE_OF_FULL_SCALE * _cached_case(path, cpr, observer).sensors.current_full_scale
    fmt = ", ".join
    return (f"| {name} | {cpr} | {observer} | {sigma:.3g} A | "
            f"{theta['converged']} of {runs} | "
            f"{fmt(f'{k} {n}' for k, n in sorted(floors.items()))} | "
            f"{fmt(f'{k} {n}' for k, n in sorted(plain.items()))} | {worst:.3g} q | "
            f"{est:.3g} rad/s | {wall:.0f} s |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--no-sweep", action="store_true")
    a = ap.parse_args(argv)
    print(f"(a) {a.duration:g} s from x0, no noise\n")
    print("| config | full-state loop: verdict | θ at the end | settling |\n|---|---|---|---|")
    for name, path in CONFIGS.items():
        print(full_state_row(name, path, a.duration), flush=True)
    print("\n| config | counts/rev | observer | certificate | verdict (SIL floors) | "
          "verdict (sensors' floors) | θ at the end | θ, i swing in the tail | "
          "settling (one count) | max \\|ω − ω̂\\| in the tail | time |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, path in CONFIGS.items():
        for cpr in ENCODERS:
            for obs in OBSERVERS:
                print(one_run(name, path, cpr, obs, a.duration), flush=True)
    if a.no_sweep:
        return
    print(f"\n(b) {a.runs} runs of {a.duration:g} s, friction ±30 %, inertia ±20 %, "
          f"current noise σ = {NOISE_OF_FULL_SCALE:.0%} of the full scale\n")
    print("| config | counts/rev | observer | σ | converged (θ within one count) | "
          "verdicts (sensors' floors) | verdicts (SIL floors) | largest \\|θ_end\\| | "
          "largest RMS \\|ω − ω̂\\| in the tail | time |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    with ProcessPoolExecutor(a.jobs) as pool:
        for name, path in CONFIGS.items():
            for cpr in ENCODERS:
                for obs in SWEPT:
                    print(sweep_row(pool, name, path, cpr, obs, a.runs, a.duration),
                          flush=True)


if __name__ == "__main__":
    main()
