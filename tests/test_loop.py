"""The closed-loop driver shared by SIL and PIL."""

import math

import numpy as np

from tpgen.verify.loop import closed_loop


def _quantize(x):
    return [int(math.floor(v * 256 + 0.5)) for v in x]


def test_driver_against_a_hand_written_loop():
    step = lambda w: -(w[0] // 2) - w[1]                  # noqa: E731 - integer law
    advance = lambda x, u: (x[0] + 0.01 * x[1], x[1] + u)  # noqa: E731 - a double integrator
    run = closed_loop(step, advance, _quantize, (1.0, 0.0), 50, 1 / 256)
    x, X, U = (1.0, 0.0), [], []
    for _ in range(50):
        w = _quantize(x)
        X.append(w)
        U.append(step(w))
        x = advance(x, U[-1] / 256)
    assert run.samples == 50
    assert run.x_words.tolist() == X and run.u_words.tolist() == U
    assert tuple(run.x[-1]) == x


def test_driver_stops_at_a_non_finite_state():
    calls = []

    def advance(x, u):
        calls.append(u)
        return (math.nan,) if len(calls) == 3 else (x[0] + u,)
    seen = []
    run = closed_loop(lambda w: 1, advance, _quantize, (0.0,), 10, 1.0,
                      progress=lambda d, t: seen.append((d, t)), progress_every=1)
    assert run.samples == 3 and len(run.u_words) == 3 and len(calls) == 3
    assert np.isnan(run.x[3, 0]) and np.all(np.isnan(run.x[4:]))
    assert run.x[:3, 0].tolist() == [0.0, 1.0, 2.0]
    assert seen[0] == (0, 10)
