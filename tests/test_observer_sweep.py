"""SIL of an observer module under sensor noise (issue 23): the verdict's limit-cycle
floors from the sensors' noise (:func:`tpgen.verify.observer_loop.noise_floors`), and
``sil --sweep`` of an observer module.

The walk-through motor (examples/my_motor_tuned.toml) with [sensors]
observer_decay_rate = 1000, a 2000-count encoder and a 12-bit ADC of ±20 A; the bad
observer is placed at −100, −200, −300 1/s (no certificate).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tpgen.codegen.manifest import Module
from tpgen.control.output_feedback import resolved_sensors
from tpgen.verify.observer_loop import NOISE_FLOOR_SIGMA, noise_floors, noise_sigma
from tpgen.verify.sil import run_sil
from tpgen.verify.verdict import OSC_FLOOR_LSB, judge
from tests.test_observer_sil import SENSORS, _emit

BAD = {k: v for k, v in SENSORS.items() if k != "observer_decay_rate"} | {
    "observer_poles": [-100.0, -200.0, -300.0]}


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    return _emit(tmp_path_factory.mktemp("noisy"), SENSORS | {"current_noise": 0.05})[0]


def test_noise_is_not_a_limit_cycle(noisy):
    """σ_ν = 0.05 A: 0 mismatches and "converged". With the LSB floors alone the same
    run is a "limit cycle" (ω ±0.002 rad/s, 4 LSB of ω being 2.4·10⁻⁷), so the noise
    floors are what changed the verdict; ω's floor is 4 σ_ω of the linear loop
    (σ_ω = 1.72·10⁻³ rad/s, above the 1.40·10⁻³ the friction leaves in the tail)."""
    r = run_sil(noisy, duration=1.0)
    assert r.mismatches == 0 and r.verdict.verdict == "converged"
    d = Module.from_dir(noisy).designed()
    s = resolved_sensors(d.cfg)
    sig = noise_sigma(d, s)
    assert sig[1] == pytest.approx(1.72e-3, rel=0.02)
    tail = r.x[-2000:]
    assert 0.5 * sig[1] < float(np.std(tail[:, 1])) < sig[1]
    floors = noise_floors(d, s)
    assert floors == pytest.approx([NOISE_FLOOR_SIGMA * v for v in sig])
    m = Module.from_dir(noisy)
    fu = 2.0 ** -m.output.frac_bits
    lsb = [2.0 ** -i.frac_bits for i in m.inputs]
    lsb[0], lsb[2] = max(lsb[0], s.theta_quantum), max(lsb[2], s.current_quantum)
    old = judge(r.x, r.u_words * fu, m.sample_time_s, u_max=d.cfg.control.u_max,
                lsb=lsb, u_lsb=fu)
    assert old.verdict == "limit cycle" and old.amplitude["omega"] > OSC_FLOOR_LSB * lsb[1]
    assert old.amplitude["omega"] < floors[1]


def test_no_noise_no_noise_floors(noisy):
    """Without noise (or without the current measured) the floors are the LSB ones."""
    d = Module.from_dir(noisy).designed()
    s = resolved_sensors(d.cfg)
    assert noise_floors(d, dataclasses.replace(s, current_noise=0.0)) is None
    quiet = noise_sigma(d, dataclasses.replace(s, delay=False))
    assert quiet is not None and np.all(quiet > 0)


@pytest.mark.parametrize("sigma", [0.0, 1e-4])
def test_a_real_limit_cycle_is_still_one(tmp_path, sigma):
    """The bad observer hunts (ω ±0.0019 rad/s, i ±0.011 A, period 4–8 ms, without
    noise and with 0.1 mA): still a "limit cycle", the noise floors raised (ω's to
    8.4·10⁻⁴ rad/s at 0.1 mA) but below the cycle."""
    out = _emit(tmp_path, BAD | {"current_noise": sigma})[0]
    r = run_sil(out, duration=1.0)
    assert r.mismatches == 0 and r.verdict.verdict == "limit cycle"
    assert r.verdict.amplitude["omega"] > 1e-3
    d = Module.from_dir(out).designed()
    floors = noise_floors(d, resolved_sensors(d.cfg))
    if sigma:
        assert 5e-4 < floors[1] < r.verdict.amplitude["omega"]
    else:
        assert floors is None
