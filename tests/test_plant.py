"""The compiled plant (emit --target plant) against the Python plant; sweeps."""

import json

import numpy as np

from tpgen.verify.compiled import CompiledPlant, plant_module_dir
from tpgen.control.simulate import plant_function, rk4, rk4_substeps


def test_compiled_plant_matches_python_plant(preset):
    cfg = preset.cfg
    adv = CompiledPlant.load(plant_module_dir(cfg)).stepper()
    f = plant_function(cfg.servo)
    Ts = cfg.control.sample_time
    n = rk4_substeps(Ts)
    x = y = tuple(cfg.simulation.x0)
    rng = np.random.default_rng(0)
    worst = 0.0
    for k in range(int(round(1.0 / Ts))):             # 1 s, random-ish input
        u = 10.0 * np.sin(2 * np.pi * 3 * k * Ts) + rng.normal(0, 1)
        x = adv(x, u)
        y = rk4(f, *y, u, Ts / n, n)
        worst = max(worst, max(abs(a - b) / max(abs(b), 1e-12) for a, b in zip(x, y)))
    assert worst <= 1e-9
    assert abs(y[1]) > 0.1                            # the plant actually moved


def test_sil_compiled_and_python_plant_agree(dsp_dir):
    from tpgen.verify.sil import run_sil
    a = run_sil(dsp_dir, case="nm-tp", duration=0.5, plant="compiled")
    b = run_sil(dsp_dir, case="nm-tp", duration=0.5, plant="python")
    assert a.plant == "compiled" and b.plant == "python-rk4"
    assert np.array_equal(a.u_words, b.u_words)
    assert np.allclose(a.x, b.x, rtol=1e-9, atol=1e-15)


def test_emit_plant_cli(cli, tmp_path):
    out = tmp_path / "p"
    r = cli("emit", "--unsafe-unstable-plant", "--target", "plant", "-o", out, "--json")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["target"] == "plant" and m["substeps"] == 2
    assert sorted(p.name for p in out.iterdir()) == ["dc_servo_plant.c", "dc_servo_plant.h",
                                                     "manifest.json"]


def test_sweep(dsp_dir, cli):
    from tpgen.verify.sil import run_sweep
    r = run_sweep(dsp_dir, 12, duration=0.5, seed=3)
    # 0.5 s is too short for the preset's -1 1/s pole to settle: inconclusive, exit 1
    assert r.runs == 12 and r.verdicts == {"inconclusive": 12} and r.mismatches == 0
    f = r.factors
    assert np.all((0.7 <= f[:, 0]) & (f[:, 0] <= 1.3) & (0.8 <= f[:, 1]) & (f[:, 1] <= 1.2))
    assert len(np.unique(r.final_theta)) == 12        # the variations change the loops
    assert r.worst_dtheta < 1e-6
    assert run_sweep(dsp_dir, 12, duration=0.5, seed=3).summary()["worst_abs_du_v"] == \
        r.summary()["worst_abs_du_v"]                 # seeded
    res = cli("sil", dsp_dir, "--sweep", "3", "--duration", "0.2", "--json")
    assert res.returncode == 1, res.stderr
    s = json.loads(res.stdout)
    assert s["converged"] == 0 and s["verdicts"] == {"inconclusive": 3} and not s["pass"]
