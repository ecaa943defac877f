"""The certificate claims its decay inside the region where no vertex gain saturates u
(issue 20: a certificate claims only what holds for the plant; the LMI design at
20 1/s on small_servo saturates early and V decays at 12.9 1/s there)."""

import numpy as np
import pytest

from tpgen.control.certify import unsaturated_level
from tpgen.verify.verdict import decay_check


def test_unsaturated_level_is_the_largest_unsaturated_ellipsoid():
    P = np.array([[2.0, 0.0], [0.0, 0.5]])
    K = np.array([[[3.0, 4.0]], [[1.0, 0.0]]])       # two vertex gains (R, m, k)
    c = unsaturated_level(P, K, 10.0)
    # K P^-1 K' = 9/2 + 16/0.5 = 36.5 for the first gain: c = 100 / 36.5
    assert c == pytest.approx(100.0 / 36.5)
    # on the boundary xᵀPx = c the largest |K_1 x| is u_max exactly
    L = np.linalg.cholesky(np.linalg.inv(P))
    th = np.linspace(0, 2 * np.pi, 20001)
    X = np.sqrt(c) * (L @ np.vstack([np.cos(th), np.sin(th)])).T
    assert np.max(np.abs(X @ K[0, 0])) == pytest.approx(10.0, rel=1e-6)
    assert np.max(np.abs(X @ K[1, 0])) < 10.0


def _run():
    """x = x0 held for 1 s (u at its limit: the loop barely moves), then e^{-(t-1)}."""
    t = np.linspace(0.0, 6.0, 6001)
    g = np.where(t < 1.0, 1.0, np.exp(-(t - 1.0)))
    x = np.outer(g, [1.0, 0.0, 0.0])
    return x, t


def test_decay_is_measured_from_where_the_run_enters_the_region():
    x, t = _run()
    cert = {"verdict": "certified", "decay_rate": 1.0, "P": np.eye(3).tolist(),
            "floor": 1e-12, "region": 0.9}
    d = decay_check(x, t, cert, lsb=[1e-9, 1e-9, 1e-9])
    assert d["ok"] and d["from_s"] == pytest.approx(1.053, abs=2e-3)   # V = 0.9 there
    assert d["measured_rate"] == pytest.approx(1.0, rel=1e-3)
    del cert["region"]                     # measured from t = 0: the flat second fails
    d = decay_check(x, t, cert, lsb=[1e-9, 1e-9, 1e-9])
    assert not d["ok"] and d["measured_rate"] < 0.9


def test_a_run_that_never_enters_the_region_is_not_judged_by_the_certificate():
    x, t = _run()
    cert = {"verdict": "certified", "decay_rate": 1.0, "P": np.eye(3).tolist(),
            "floor": 1e-12, "region": 1e-20}
    d = decay_check(x, t, cert, lsb=[1e-9, 1e-9, 1e-9])
    assert d["ok"] and "never enters" in d["skipped"]
