"""Issue 22, items 12 and 13a: warnings that are invariant to the point count, grid
parity judged per entry, an unstable frozen or sampled loop named in ``tpgen design``
with the key that fixes it, and a run too long for the sample time blamed on
``control.sample_time`` when the user never set ``simulation.duration``."""

import copy

import pytest

from tpgen.errors import ConfigError
from tpgen.model.config import MAX_SAMPLES, config_from_dict, load_config


def _raw(name="dc-servo"):
    return copy.deepcopy(load_config(name).raw)


def test_a_too_fine_sample_time_names_control_sample_time():
    raw = _raw()
    raw["control"]["sample_time"] = 1e-6
    del raw["simulation"]["duration"]                 # the default 8 s run
    with pytest.raises(ConfigError) as exc:
        config_from_dict(raw)
    e = exc.value
    assert e.key == "control.sample_time"
    assert "8000000 samples" in e.message and f"({MAX_SAMPLES})" in e.message
    assert "control.sample_time >= 2e-06 s" in e.message
    assert "simulation.duration <= 4 s" in e.message
    # a duration the user did set is still the one named
    raw["simulation"]["duration"] = 8.0
    with pytest.raises(ConfigError) as exc:
        config_from_dict(raw)
    assert exc.value.key == "simulation.duration"


def _report(raw):
    from tpgen.pipeline import design_servo
    from tpgen.report.summary import DesignReport
    return DesignReport.of(design_servo(config_from_dict(raw)))


def test_design_names_an_unstable_frozen_loop_first():
    """A pole at +20 1/s on the refined-grid motor (sign_gain 20, clean otherwise): the
    first warning of ``tpgen design`` is the unstable loop with control.poles, before
    the plant gate's and any blend advice."""
    raw = _raw("examples/my_motor.toml")
    raw["tp"]["grid"], raw["friction"]["sign_gain"] = "refined", 20.0
    assert _report(raw).warnings == ()
    raw["control"]["poles"] = [20.0, -200.0, -1000.0]
    ws = _report(raw).warnings
    assert ws[0] == ("the closed loop is unstable: max Re(eig) = 20 1/s (worst frozen "
                     "blend at omega = 50) [control.poles]")


def test_design_names_an_unstable_sampled_loop_first():
    """The 24 V motor of examples/my_motor.toml (sign_gain 500, 1001 uniform points):
    its sampled loop at 1e-4 s has |eig| 1.257; design says so first, with the key."""
    ws = _report(_raw("examples/my_motor.toml")).warnings
    assert ws[0].startswith("the sampled loop at 0.0001 s is unstable: max |eig| = 1.2569")
    assert ws[0].endswith("sample faster [control.sample_time]")
    assert not any("[control.sample_time]" in w for w in ws[1:])


def test_parity_is_judged_per_entry():
    """The preset at sign_gain 240 on 100 uniform points: vertex a22 is -677 there and
    -4531 at 99 or 101 points, a change of 5.7 times the entry, though less than the
    largest vertex entry (Ke/La = 4600): the old whole-matrix measure said 0.84 and did
    not warn."""
    from tpgen.control import quality
    from tpgen.pipeline import _transform
    raw = _raw()
    raw["friction"]["sign_gain"], raw["tp"]["points"] = 240.0, 100
    cfg = config_from_dict(raw)
    m = _transform(cfg, cfg.tp.hull)
    assert round(float(m.vertices[..., 1, 1].min()), 1) == -677.1
    assert quality.parity_change(cfg, m, _transform) == pytest.approx(5.693, abs=1e-3)
    (w,) = quality.check_parity(cfg, m, _transform)
    assert "tp.points = 100 ± 1 changes a vertex entry by 5.69 times its size" in w
    # the published preset (a22 -6239 at 1370 points, -9426 at 1369 or 1371) stays under
    cfg = load_config("dc-servo")
    m = _transform(cfg, cfg.tp.hull)
    assert quality.parity_change(cfg, m, _transform) == pytest.approx(0.5108, abs=1e-4)
    assert quality.check_parity(cfg, m, _transform) == []


@pytest.mark.parametrize("name", ["examples/my_motor_tuned.toml", "dc-servo"])
def test_tp_error_warning_does_not_depend_on_the_point_count(name):
    """One singular value (tp.keep = 1) is a poor model at any point count: it warns at
    101, 1001 and 10001 points (the tuned motor's ratio 66 to 67.5 %, the preset's 170 to
    174 %); the ratio against sigma_1 fell as 1/sqrt(points) and went silent at 1001 and
    10001 (the tuned motor: 6.8 %, 2.2 %, 0.69 %). The good model (keep from tp.tol) on
    the tuned motor's refined grid warns at none (3.0 %, 0.019 %, 0.0003 %)."""
    import dataclasses
    from tpgen.control import quality
    from tpgen.pipeline import _transform
    base = load_config(name)
    hull = "cno" if base.tp.hull == "auto" else base.tp.hull
    ratios = {}
    for keep in (1, None):
        for n in (101, 1001, 10001):
            cfg = dataclasses.replace(base, tp=dataclasses.replace(base.tp, points=n,
                                                                   keep=keep))
            m = _transform(cfg, hull)
            ratios[keep, n] = quality.tp_error_ratio(m)
            warns = quality.check_tp_error(m, cfg)
            if keep == 1:
                (w,) = warns
                assert "of the RMS norm of S(p) over the grid" in w
            elif base.tp.grid == "refined":
                assert warns == []
    one = [ratios[1, n] for n in (101, 1001, 10001)]
    assert max(one) / min(one) < 1.05                # invariant, not 1/sqrt(points)
    if name == "dc-servo":
        assert 1.6 < min(one)
    else:
        assert 0.6 < min(one) < 0.7 and ratios[None, 101] < 0.035
