"""Certificates of random variants claim no more than the plant does (issue 20: over 50
certified random variants the plant decayed 1.5-445 x slower than certified at the
equilibrium). A decay rate alpha of V for every convex combination of the vertex loops
implies Re λ ≤ −alpha for the frozen plant loop at every ω where the plant lies in the
polytope; so a certified rate above the plant's slowest frozen decay is false. Variants
of the 24 V motor (not the configs the design was tuned on): inertia, friction, sign
gain and decay rate drawn at random (seeded)."""

import copy

import numpy as np
import pytest

from tpgen.control.plantloop import plant_loop_check
from tpgen.model.config import config_from_dict, load_config
from tpgen.pipeline import certificate_record, certify_servo, design_servo

from .conftest import ROOT

BASE = load_config(str(ROOT / "examples" / "my_motor_tuned.toml")).raw


def _variant(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    raw = copy.deepcopy(BASE)
    raw["name"] = f"variant{seed}"
    raw["motor"]["J"] *= float(rng.uniform(0.5, 2.0))
    f = float(rng.uniform(0.5, 2.0))
    for k in ("Fc", "Fs"):
        raw["friction"][k] *= f
    raw["friction"]["sign_gain"] = float(rng.uniform(10.0, 60.0))
    raw["control"]["decay_rate"] = float(rng.uniform(0.5, 40.0))
    return raw


@pytest.mark.parametrize("seed", range(6))
def test_certified_rate_is_not_above_the_plants_frozen_decay(seed):
    d = design_servo(config_from_dict(_variant(seed)))
    cert = certify_servo(d)
    check = plant_loop_check(d)
    rec = certificate_record(cert, check, d)
    assert check.inclusion.holds                  # the refined grid holds the plant
    slowest = -check.continuous_max_real          # the plant's slowest frozen decay
    assert rec["verdict"] == "certified", rec["reason"]
    assert rec["decay_rate"] >= 0.99 * d.cfg.control.decay_rate   # what was asked
    assert rec["decay_rate"] <= slowest * (1 + 1e-6), (rec["decay_rate"], slowest)


@pytest.mark.parametrize("seed", range(2))
def test_a_polytope_that_misses_the_plant_certifies_nothing_for_it(seed):
    """The same variants on an even uniform grid (ω = 0 unsampled): the certificate of
    the TP model is kept as model_decay_rate, and the verdict for the plant is "not
    certified" (before, it was "certified" at a rate the plant does not reach)."""
    raw = _variant(seed)
    raw["tp"].update(grid="uniform", points=1000)
    d = design_servo(config_from_dict(raw))
    cert = certify_servo(d)
    check = plant_loop_check(d)
    rec = certificate_record(cert, check, d)
    assert not check.inclusion.holds and check.inclusion.worst_point == [0.0]
    assert cert.certified                          # on the TP model
    assert rec["verdict"] == "not certified" and rec["decay_rate"] is None
    assert rec["model_decay_rate"] == cert.decay_rate
    assert "leaves the polytope at omega = 0" in rec["reason"]
