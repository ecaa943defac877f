"""How the dc-servo preset's friction parameters were found (the paper prints none).

With the Hess–Soom (Lorentzian Stribeck) model and the smooth sign k = 500, for a given
Stribeck velocity ωs the three remaining parameters (Fv, Fc, Fs) are fixed by three
published figures:

    p(±4) = −20.2,   p(±4/1369) = −6239,   σ₂(S_ω) = 10.61·10³

(σ₁ then comes out within 0.1 % of 197.32·10³). That leaves a one-parameter family in ωs;
the open-loop observations pick the member: break-away voltage Ra·Fs/Kt ≈ 2 V and the
Coulomb (stick) voltage Ra·Fc/Kt ≈ 1.2 V, by least squares of the relative errors, which
gives ωs ≈ 0.00155 rad/s (break-away 2.00 V, Coulomb level 1.42 V).

Run: python examples/fit_preset_friction.py
"""

import copy

import numpy as np
from scipy.optimize import fsolve, minimize_scalar

from tpgen.model.config import PRESETS, config_from_dict
from tpgen.model.servo import servo_lpv
from tpgen.tp.transform import transform

BASE = copy.deepcopy(PRESETS["dc-servo"])
M = BASE["motor"]


def model_for(ws, Fv, Fc, Fs):
    d = copy.deepcopy(BASE)
    d["friction"].update(ws=float(ws), Fv=float(Fv), Fc=float(Fc), Fs=float(max(Fs, Fc)))
    return config_from_dict(d)


def figures(cfg):
    m = transform(servo_lpv(cfg.servo), [cfg.tp.domain], [cfg.tp.points], error_points=0)
    g = m.grid[0]
    p = cfg.servo.p(np.array([g[-1], g[len(g) // 2]]))
    return p[0], p[1], m.singular_values[0][:2]


def solve(ws):
    J = M["J"]

    def F(v):
        Fv, Fc, dF = v * J
        a, b, s = figures(model_for(ws, Fv, Fc, Fc + dF))
        return [a + 20.2, (b + 6239) / 100, (s[1] - 10.61e3) / 100]
    v = fsolve(F, [13.5, 26.8, 10.0], xtol=1e-13)
    Fv, Fc, dF = v * J
    return Fv, Fc, Fc + dF


def main():
    g = M["Kt"] / M["Ra"]                     # torque per volt at standstill

    def cost(lws):
        Fv, Fc, Fs = solve(np.exp(lws))
        return ((Fs / g - 2.0) / 2.0) ** 2 + ((Fc / g - 1.2) / 1.2) ** 2
    r = minimize_scalar(cost, bounds=(np.log(5e-4), np.log(0.05)), method="bounded")
    ws = float(f"{np.exp(r.x):.3g}")
    Fv, Fc, Fs = solve(ws)
    a, b, s = figures(model_for(ws, Fv, Fc, Fs))
    print(f"ws = {ws:g} rad/s   Fv = {Fv:.12g}   Fc = {Fc:.12g}   Fs = {Fs:.12g}")
    print(f"p(4) = {a:.6f}, p(4/1369) = {b:.6f}, singular values {s[0]:.6g}, {s[1]:.6g}")
    print(f"break-away {Fs / g:.3f} V, Coulomb level {Fc / g:.3f} V")
    f = BASE["friction"]
    print(f"preset:  ws = {f['ws']:g}   Fv = {f['Fv']:.12g}   Fc = {f['Fc']:.12g}   "
          f"Fs = {f['Fs']:.12g}")


if __name__ == "__main__":
    main()
