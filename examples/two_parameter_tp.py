"""tpgen.tp.transform as a library: a 2-parameter LPV system, its hull, vertices, weights.

Run: python examples/two_parameter_tp.py
"""

import numpy as np

import tpgen


def S(P):
    """Vectorised S(p) = [A(p) B]: a mass-spring-damper with p1 = stiffness, p2 = speed."""
    P = np.atleast_2d(P)
    k, v = P[:, 0], P[:, 1]
    out = np.zeros((len(P), 2, 3))
    out[:, 0, 1] = 1.0
    out[:, 1, 0] = -k
    out[:, 1, 1] = -0.2 - 0.5 * np.tanh(3 * v) * v      # speed-dependent damping
    out[:, 1, 2] = 1.0
    return out


S.vectorized = True

m = tpgen.transform(S, [(1.0, 4.0), (-2.0, 2.0)], [41, 81], hull="cno")
print("ranks", m.ranks, " vertices", m.vertices.shape[:2])
print("singular values", [np.round(s[:4], 3).tolist() for s in m.singular_values])
print("TP error: max %.3g, mean %.3g" % (m.error["max"], m.error["mean"]))
print("weights at p = (2.2, 0.3):", [np.round(w, 4).tolist() for w in m.weight([2.2, 0.3])])
print("S_TP(2.2, 0.3) =\n", np.round(m.evaluate([2.2, 0.3]), 4))
