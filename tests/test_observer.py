"""The TP observer's design stage (issue 23, step 1): the [sensors] table, per-vertex
pole placement, the LMI design with a common P, the certificate and its numpy re-check,
and a simulated observer that converges as the certificate says.

Run on the preset with the refined grid and on the walk-through motor
(examples/my_motor_tuned.toml), both two-vertex TP models.
"""

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sl

from tpgen.control import observer as O
from tpgen.control.simulate import sampled_run
from tpgen.errors import ConfigError, DesignError
from tpgen.model.config import config_from_dict, load_config
from tpgen.model.sensors import SENSOR_KEYS, parse_sensors
from tpgen.pipeline import design_servo

ROOT = Path(__file__).resolve().parents[1]
C_DEFAULT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])      # θ and i measured
# placed poles whose gains have a common P on both configs (slower ones need not)
POLES = (-9000.0, -10000.0, -11000.0)
RATES = {"preset": 1000.0, "motor": 3000.0}


def _preset_refined():
    raw = load_config("dc-servo").to_dict()
    raw = copy.deepcopy(raw)
    raw["tp"]["grid"] = "refined"
    return config_from_dict(raw)


@pytest.fixture(scope="module", params=["preset", "motor"])
def servo(request):
    cfg = (_preset_refined() if request.param == "preset"
           else load_config(ROOT / "examples" / "my_motor_tuned.toml"))
    d = design_servo(cfg)
    return request.param, d, cfg.control.sample_time


def _zoh(V, Ts):
    """(Φ_r, Γ_r) by scipy's expm of the augmented matrix, independently of certify.zoh."""
    out = []
    for S in V.reshape(-1, 3, 4):
        M = np.zeros((4, 4))
        M[:3, :] = S * Ts
        E = sl.expm(M)
        out.append((E[:3, :3], E[:3, 3:]))
    return np.stack([a for a, _ in out]), np.stack([b for _, b in out])


def _rho_of(P, E):
    """max over r of ‖E_r‖_P: sqrt λ_max(E_rᵀ P E_r, P) (scipy, generalised eig)."""
    return max(math.sqrt(max(sl.eigh(Er.T @ P @ Er, P, eigvals_only=True))) for Er in E)


# --- [sensors] validation ----------------------------------------------------------

def test_sensors_defaults_and_derived_quantities():
    s = parse_sensors({"observer_decay_rate": 500.0})
    assert s.measured == ("theta", "current") and s.estimated == ("omega",)
    assert s.C.tolist() == C_DEFAULT.tolist()
    assert (s.encoder_cpr, s.gear_ratio, s.adc_bits, s.delay) == (2000, 1.0, 12, True)
    assert s.theta_quantum == pytest.approx(2 * math.pi / 2000, rel=1e-15)
    assert s.current_quantum is None                      # full scale set at hook-up
    g = parse_sensors({"encoder_cpr": 500, "gear_ratio": 4.0, "current_full_scale": 8.0,
                       "adc_bits": 10, "observer_poles": [-1, [-2, 3], [-2, -3]]})
    assert g.theta_quantum == pytest.approx(2 * math.pi / 2000, rel=1e-15)
    assert g.current_quantum == pytest.approx(16.0 / 1024, rel=1e-15)
    assert g.observer_method == "place" and g.observer_poles[1] == complex(-2, 3)
    full = parse_sensors({"measured": ["current", "omega", "theta"]})
    assert full.full_state and full.C.tolist() == np.eye(3).tolist()
    assert full.observer_method is None
    assert parse_sensors(None).full_state               # no [sensors]: as before


@pytest.mark.parametrize("table, key", [
    ({"encoder": 2000, "observer_decay_rate": 1}, "sensors.encoder"),
    ({"measured": "theta", "observer_decay_rate": 1}, "sensors.measured"),
    ({"measured": ["theta", "speed"], "observer_decay_rate": 1}, "sensors.measured"),
    ({"measured": ["theta", "theta"], "observer_decay_rate": 1}, "sensors.measured"),
    ({"measured": ["omega", "current"], "observer_decay_rate": 1}, "sensors.measured"),
    ({"encoder_cpr": 0, "observer_decay_rate": 1}, "sensors.encoder_cpr"),
    ({"encoder_cpr": 2000.5, "observer_decay_rate": 1}, "sensors.encoder_cpr"),
    ({"gear_ratio": -1, "observer_decay_rate": 1}, "sensors.gear_ratio"),
    ({"current_full_scale": 0, "observer_decay_rate": 1}, "sensors.current_full_scale"),
    ({"adc_bits": 7, "observer_decay_rate": 1}, "sensors.adc_bits"),
    ({"adc_bits": 17, "observer_decay_rate": 1}, "sensors.adc_bits"),
    ({"current_offset": "0", "observer_decay_rate": 1}, "sensors.current_offset"),
    ({"current_full_scale": 2.0, "current_offset": 2.0, "observer_decay_rate": 1},
     "sensors.current_offset"),
    ({"current_gain_error": 0.5, "observer_decay_rate": 1}, "sensors.current_gain_error"),
    ({"current_noise": -1e-3, "observer_decay_rate": 1}, "sensors.current_noise"),
    ({"current_noise": math.inf, "observer_decay_rate": 1}, "sensors.current_noise"),
    ({"delay": 1, "observer_decay_rate": 1}, "sensors.delay"),
    ({}, "sensors.observer_poles"),
    ({"observer_poles": [-1, -2, -3], "observer_decay_rate": 1}, "sensors.observer_poles"),
    ({"observer_poles": [-1, -2]}, "sensors.observer_poles"),
    ({"observer_poles": [-1, [-2, 1], -3]}, "sensors.observer_poles"),
    ({"observer_poles": [-1, 0, -3]}, "sensors.observer_poles[1]"),
    ({"observer_poles": [-1, True, -3]}, "sensors.observer_poles[1]"),
    ({"observer_decay_rate": 0}, "sensors.observer_decay_rate"),
    ({"measured": ["theta", "omega", "current"], "observer_poles": [-1, -2, -3]},
     "sensors.observer_poles"),
])
def test_sensors_errors_name_their_key(table, key):
    with pytest.raises(ConfigError) as exc:
        parse_sensors(table)
    assert exc.value.key == key
    assert "\n" not in str(exc.value)


def test_unknown_sensor_key_lists_the_known_ones():
    with pytest.raises(ConfigError) as exc:
        parse_sensors({"encoder_ppr": 500})
    assert all(k in exc.value.message for k in SENSOR_KEYS)


# --- designs -----------------------------------------------------------------------

def test_placed_poles_are_the_eigenvalues_of_every_vertex(servo):
    name, d, Ts = servo
    g = O.observer_gains_place(d.model, C_DEFAULT, POLES, Ts)
    Phi, _ = _zoh(d.model.vertices, Ts)
    z = np.sort(np.exp(np.array(POLES) * Ts))
    assert g.L.shape == (2, 3, 2)
    for r in range(2):
        got = np.sort_complex(np.linalg.eigvals(Phi[r] - g.L[r] @ C_DEFAULT))
        assert np.max(np.abs(got - z) / np.abs(z)) < 1e-9
    # the vertices differ, so do their gains (a shared L would not need a TP observer)
    assert np.max(np.abs(g.L[0] - g.L[1])) > 1e-3 * np.max(np.abs(g.L))


def test_placed_complex_poles_with_theta_only(servo):
    _, d, Ts = servo
    s = np.array([-4000.0, -3000 + 2000j, -3000 - 2000j])
    C = C_DEFAULT[:1]
    g = O.observer_gains_place(d.model, C, s, Ts)
    Phi, _ = _zoh(d.model.vertices, Ts)
    z = np.sort_complex(np.exp(s * Ts))
    for r in range(2):
        got = np.sort_complex(np.linalg.eigvals(Phi[r] - g.L[r] @ C))
        assert np.max(np.abs(got - z) / np.abs(z)) < 1e-9


def test_an_unobservable_output_is_refused_naming_the_sensors():
    d = design_servo(_preset_refined())
    with pytest.raises(DesignError) as exc:        # i alone never sees θ
        O.observer_gains_place(d.model, [[0.0, 0.0, 1.0]], POLES, 5e-5)
    assert exc.value.key == "sensors.measured" and "not observable" in exc.value.message


def test_lmi_design_reaches_its_rate_and_its_P_passes_the_check(servo):
    name, d, Ts = servo
    alpha = RATES[name]
    g = O.observer_gains_lmi(d.model, C_DEFAULT, alpha, Ts)
    assert g.method == "lmi" and g.decay_rate == alpha
    Phi, _ = _zoh(d.model.vertices, Ts)
    E = Phi - g.L @ C_DEFAULT
    rho = math.exp(-alpha * Ts)
    assert _rho_of(g.P, E) < rho                  # the design's own P contracts by ρ
    cert = O.ObserverCertificate("common-lyapunov", rho, alpha, g.P, "", Ts, 2)
    assert O.check_certificate(cert, d.model, C_DEFAULT, g.L, Ts)
    found = O.certify_observer(d.model, C_DEFAULT, g.L, Ts)
    assert found.kind == "common-lyapunov" and found.decay_rate >= alpha
    assert found.rho == pytest.approx(math.exp(-found.decay_rate * Ts), rel=1e-12)
    assert O.check_certificate(found, d.model, C_DEFAULT, g.L, Ts)
    assert _rho_of(found.P, E) <= found.rho


def test_an_unreachable_lmi_rate_is_refused_with_the_largest_one():
    d = design_servo(load_config(ROOT / "examples" / "my_motor_tuned.toml"))
    with pytest.raises(DesignError) as exc:
        O.observer_gains_lmi(d.model, C_DEFAULT, 40000.0, 1e-4)
    assert exc.value.key == "sensors.observer_decay_rate"
    largest = float(exc.value.message.split("reach is ")[1].split(" ")[0])
    assert 1e4 < largest < 4e4
    O.observer_gains_lmi(d.model, C_DEFAULT, 0.9 * largest, 1e-4)    # and it is reached


def test_certificate_of_placed_gains_and_of_slow_ones(servo):
    _, d, Ts = servo
    g = O.observer_gains_place(d.model, C_DEFAULT, POLES, Ts)
    cert = O.certify_observer(d.model, C_DEFAULT, g.L, Ts)
    assert cert.kind == "common-lyapunov" and 0 < cert.rho < 1
    assert O.check_certificate(cert, d.model, C_DEFAULT, g.L, Ts)
    assert "premise" in cert.claim and "Not claimed" in cert.claim
    # no rate beyond the vertices' own slowest placed pole can be proved
    assert cert.decay_rate <= 9000.0 * (1 + 1e-9)


def test_a_failing_P_or_rho_is_refused(servo):
    _, d, Ts = servo
    g = O.observer_gains_lmi(d.model, C_DEFAULT, 1000.0, Ts)
    cert = O.certify_observer(d.model, C_DEFAULT, g.L, Ts)
    assert O.check_certificate(cert, d.model, C_DEFAULT, g.L, Ts)
    Phi, _ = _zoh(d.model.vertices, Ts)
    E = Phi - g.L @ C_DEFAULT
    # ρ below what P proves
    tight = O.ObserverCertificate(cert.kind, 0.999 * _rho_of(cert.P, E), cert.decay_rate,
                                  cert.P, cert.claim, Ts, 2)
    assert not O.check_certificate(tight, d.model, C_DEFAULT, g.L, Ts)
    # P stretched along θ by 10⁶ (positive definite, but no Lyapunov matrix: checked)
    Pb = cert.P.copy()
    Pb[0, :] *= 1e3
    Pb[:, 0] *= 1e3
    assert _rho_of(Pb, E) > cert.rho
    bad = O.ObserverCertificate(cert.kind, cert.rho, cert.decay_rate, Pb, "", Ts, 2)
    assert not O.check_certificate(bad, d.model, C_DEFAULT, g.L, Ts)
    # P not positive definite
    w, V = np.linalg.eigh(cert.P)
    Pn = (V * np.r_[-w[0], w[1:]]) @ V.T
    neg = O.ObserverCertificate(cert.kind, cert.rho, cert.decay_rate, Pn, "", Ts, 2)
    assert not O.check_certificate(neg, d.model, C_DEFAULT, g.L, Ts)
    none = O.ObserverCertificate("none", None, None, None, "", Ts, 2)
    assert not O.check_certificate(none, d.model, C_DEFAULT, g.L, Ts)


# --- the observer in a loop --------------------------------------------------------

@pytest.mark.parametrize("method", ["place", "lmi"])
def test_observer_converges_on_the_tp_model_as_certified(servo, method):
    """The TP model's plant x_{k+1} = Σ w_r(ω_k)(Φ_r x_k + Γ_r u_k), scheduled by the
    ω and driven by the u of a sampled nonlinear run; the observer starts 0.05 rad,
    20 rad/s and 1 A off and must contract in the P norm at least as ρ^k."""
    name, d, Ts = servo
    g = (O.observer_gains_place(d.model, C_DEFAULT, POLES, Ts) if method == "place"
         else O.observer_gains_lmi(d.model, C_DEFAULT, RATES[name], Ts))
    cert = O.certify_observer(d.model, C_DEFAULT, g.L, Ts)
    assert cert.certified
    n = 400
    run = sampled_run(d, "nm-tp", duration=n * Ts)
    omega, U = run.x[:, 1], run.u
    W = np.stack([O.flat_weights(d.model, [om]) for om in omega[:n]])
    assert np.ptp(W[:, 0]) > 0.05                 # the premise does move the blend
    Phi, Gam = _zoh(d.model.vertices, Ts)
    x, xh = run.x[0].copy(), run.x[0] + np.array([0.05, 20.0, 1.0])
    e0 = x - xh
    v0 = math.sqrt(e0 @ cert.P @ e0)
    for k in range(n):
        xh = O.observer_step(d.model, g, [omega[k]], xh, [U[k]], C_DEFAULT @ x)
        x = W[k] @ (Phi @ x + Gam[:, :, 0] * U[k])
        e = x - xh
        assert math.sqrt(e @ cert.P @ e) <= cert.rho ** (k + 1) * v0 * (1 + 1e-9) + 1e-12
    assert np.all(np.abs(x - xh) < 1e-6 * np.abs(e0))


def test_placement_fixes_each_vertex_not_the_blend():
    """The preset with slow placed poles: both vertices have exactly the poles, yet the
    half-and-half blend of their error dynamics is unstable; the certificate claims
    nothing."""
    d = design_servo(_preset_refined())
    Ts = 5e-5
    g = O.observer_gains_place(d.model, C_DEFAULT, [-100.0, -200.0, -300.0], Ts)
    assert np.abs(g.eigenvalues).max() == pytest.approx(math.exp(-100 * Ts), rel=1e-9)
    E = O.error_matrices(g.Phi, g.L, C_DEFAULT)
    assert np.abs(np.linalg.eigvals(0.5 * (E[0] + E[1]))).max() > 1.01
    cert = O.certify_observer(d.model, C_DEFAULT, g.L, Ts)
    assert cert.kind == "none" and cert.P is None and "nothing is claimed" in cert.claim


def test_a_wrong_solver_answer_is_never_returned(monkeypatch):
    """Fault injection: every solver answer has its gains W_r negated. The numpy check
    refuses each one (so no design is returned), and the error says so."""
    d = design_servo(load_config(ROOT / "examples" / "my_motor_tuned.toml"))
    real = O.run_solver

    def corrupted(cp, prob):
        ok = real(cp, prob)
        for v in prob.variables():
            if v.value is not None and v.shape == (3, 2):
                v.value = -v.value
        return ok
    monkeypatch.setattr(O, "run_solver", corrupted)
    with pytest.raises(DesignError) as exc:
        O.observer_gains_lmi(d.model, C_DEFAULT, 1000.0, 1e-4)
    assert exc.value.key == "sensors.observer_decay_rate"
    assert "passes verification" in exc.value.message
