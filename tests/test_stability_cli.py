"""The stability gate of `tpgen emit`, the certificate in `tpgen design`, LMI designs from
the command line, and the configs of issue 7 changed in one line each."""

import json
import tomllib
from pathlib import Path

import pytest

from .conftest import toml_of

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "examples" / "small_servo.toml"


def small(tmp_path, **changes) -> Path:
    """examples/small_servo.toml with ``section__key=value`` changes (None deletes)."""
    d = tomllib.loads(SMALL.read_text())
    for k, v in changes.items():
        sec, key = k.split("__")
        if v is None:
            d[sec].pop(key, None)
        else:
            d[sec][key] = v
    p = tmp_path / "servo.toml"
    p.write_text(toml_of(d))
    return p


def lmi_preset_toml(tmp_path, **control) -> Path:
    from tpgen.model.config import PRESETS
    import copy
    d = copy.deepcopy(PRESETS["dc-servo"])
    del d["control"]["poles"]
    d["control"].update({"method": "lmi", "decay_rate": 0.5, "input_bound": 22.0,
                         "initial_radius": 0.1, **control})
    p = tmp_path / "lmi.toml"
    p.write_text(toml_of(d))
    return p


def test_slow_sampling_is_refused_by_emit_naming_the_sample_time(cli, tmp_path):
    cfg = small(tmp_path, control__sample_time=0.5)
    out = tmp_path / "m"
    r = cli("emit", cfg, "--target", "dsp", "-o", out)
    assert r.returncode == 2 and r.stdout == ""
    assert "control.sample_time" in r.stderr and "unstable" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists() or not any(out.iterdir())


def test_unstable_pole_is_refused_by_emit_naming_the_poles(cli, tmp_path):
    cfg = small(tmp_path, control__poles=[1.0, -300.0, -1500.0])
    out = tmp_path / "m"
    r = cli("emit", cfg, "--target", "dsp", "-o", out)
    assert r.returncode == 2 and "control.poles" in r.stderr
    assert not out.exists() or not any(out.iterdir())
    r = cli("design", cfg, "--json")            # design reports, it does not refuse
    assert r.returncode == 0
    c = json.loads(r.stdout)["certificate"]
    assert c["verdict"] == "not certified"
    assert max(c["frozen"]["continuous"]["vertex_max_real_eig"]) == pytest.approx(1.0, rel=1e-6)


def test_triple_pole_single_input_is_designed_and_emitted(cli, tmp_path):
    cfg = small(tmp_path, control__poles=[-300.0, -300.0, -300.0])
    r = cli("design", cfg, "--json")
    assert r.returncode == 0, r.stderr
    for p in json.loads(r.stdout)["closed_loop_poles"]:
        re = [x[0] if isinstance(x, list) else x for x in p]
        assert re == pytest.approx([-300.0] * 3, rel=1e-3)
    r = cli("emit", cfg, "--target", "dsp", "-o", tmp_path / "m")
    assert r.returncode == 0, r.stderr


def test_re_im_pole_pairs_from_the_readme_form(cli, tmp_path):
    cfg = small(tmp_path, control__poles=[-40.0, [-600.0, 300.0], [-600.0, -300.0]])
    r = cli("design", cfg, "--json")
    assert r.returncode == 0, r.stderr
    for p in json.loads(r.stdout)["closed_loop_poles"]:
        assert [-600.0, 300.0] in [[round(v, 6) for v in x] for x in p if isinstance(x, list)]


def test_exact_sign_default_ranges_finish(cli, tmp_path):
    from tpgen.model.config import PRESETS
    import copy
    d = copy.deepcopy(PRESETS["dc-servo"])
    d["friction"]["sign"] = "exact"
    d["tp"]["points"] = 800
    p = tmp_path / "exact.toml"
    p.write_text(toml_of(d))
    # stuck at omega ~ 0 (p = -4e20), the vertex-2 current gain -4.03 < -Ra: the plant
    # loop is unstable there (+1305 1/s), so the gate refuses it; the override emits
    r = cli("emit", p, "--target", "dsp", "-o", tmp_path / "m")
    assert r.returncode == 2 and "tp.grid" in r.stderr
    r = cli("emit", p, "--target", "dsp", "-o", tmp_path / "m", "--unsafe-unstable-plant")
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert m["certificate"]["verdict"] in ("certified", "not certified")


def test_preset_emit_warns_and_require_certificate_refuses(cli, tmp_path):
    r = cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", tmp_path / "a")
    assert r.returncode == 0
    assert "warning" in r.stderr and "not certified" in r.stderr
    m = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert m["certificate"]["verdict"] == "not certified"
    assert m["certificate"]["decay_rate"] is None
    r = cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", tmp_path / "b", "--require-certificate")
    assert r.returncode == 2 and "--require-certificate" in r.stderr
    assert not (tmp_path / "b" / "manifest.json").exists()


def test_design_json_certificate_of_an_lmi_design(cli, tmp_path):
    r = cli("design", lmi_preset_toml(tmp_path), "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["method"] == "lmi" and rep["lmi"]["decay_rate"] == 0.5
    c = rep["certificate"]
    assert set(c) >= {"verdict", "kind", "decay_rate", "continuous", "sampled", "frozen"}
    # the design's 0.5 assumes matched weights; the certificate holds for any weight
    # mismatch, bounded by the slowest loop A_r - B_r K_s (-0.5002 1/s): 0.4992
    assert c["verdict"] == "certified" and c["decay_rate"] >= 0.49
    assert len(c["continuous"]["P"]) == 3 and len(c["sampled"]["P"]) == 3


def test_lmi_example_emits_with_its_certificate_and_passes_sil(cli, tmp_path):
    out = tmp_path / "m"
    r = cli("emit", ROOT / "examples" / "dc_servo_lmi.toml", "--target", "dsp", "-o", out,
            "--require-certificate")
    assert r.returncode == 0, r.stderr
    # no warning but where the undeclared theta range came from (issue 22, item 14)
    assert [ln for ln in r.stderr.splitlines() if "warning" in ln] == [
        ln for ln in r.stderr.splitlines() if "[fixedpoint] theta is not set" in ln]
    m = json.loads((out / "manifest.json").read_text())
    assert m["certificate"]["verdict"] == "certified"
    assert m["certificate"]["decay_rate"] >= 0.4
    assert "stability: certified" in r.stdout
    r = cli("sil", out, "--duration", "30", "--json")     # the slow LMI loop settles
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["pass"] is True and s["verdict"] == "converged"
    d = s["loop"]["decay"]                               # measured on the plant: 0.588 1/s
    assert d["ok"] and d["measured_rate"] >= 0.9 * m["certificate"]["decay_rate"]


@pytest.mark.parametrize("control,key", [
    (dict(decay_rate=5.0), "control.decay_rate"),          # beyond reach with |u| <= 22
    (dict(decay_rate=0.0, input_bound=1e-4), "control.input_bound"),   # 0.5 V is feasible
])
def test_infeasible_lmi_requests_exit_2_and_emit_nothing(cli, tmp_path, control, key):
    cfg = lmi_preset_toml(tmp_path, **control)
    r = cli("design", cfg)
    assert r.returncode == 2 and key in r.stderr and "infeasible" in r.stderr
    out = tmp_path / "m"
    r = cli("emit", cfg, "--target", "dsp", "-o", out)
    assert r.returncode == 2 and r.stdout == ""
    assert not out.exists() or not any(out.iterdir())


def test_hull_auto_compares_the_hulls(cli, tmp_path):
    import copy
    from tpgen.model.config import PRESETS
    d = copy.deepcopy(PRESETS["dc-servo"])
    del d["control"]["poles"]
    d["tp"]["hull"] = "auto"
    d["control"].update(method="lmi", decay_rate=0.3, input_bound=22.0, initial_radius=0.1)
    p = tmp_path / "auto.toml"
    p.write_text(toml_of(d))
    r = cli("design", p, "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    hulls = {h["hull"]: h for h in rep["hulls"]}
    assert set(hulls) == {"snnn", "cno", "ino", "rno"}
    best = max(h["max_decay_rate"] for h in hulls.values() if h["feasible"])
    assert hulls[rep["hull"]]["max_decay_rate"] == best and best >= 0.3
    r = cli("design", small(tmp_path, tp__hull="auto"))
    assert r.returncode == 2 and "tp.hull" in r.stderr


def test_method_override_and_missing_extra(cli, tmp_path):
    r = cli("design", "--method", "lmi", "--decay-rate", "2", "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["method"] == "lmi" and rep["certificate"]["verdict"] == "certified"
    r = cli("design", "--decay-rate", "2")
    assert r.returncode == 2 and "--decay-rate" in r.stderr
    # without the optional extra: one line naming it
    stub = tmp_path / "stub"
    stub.mkdir()
    (stub / "cvxpy.py").write_text("raise ImportError('no cvxpy here')\n")
    r = cli("design", "--method", "lmi", env={"PYTHONPATH": f"{stub}:{ROOT}"})
    assert r.returncode == 2 and "tpgen[lmi]" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    # the certificate degrades to "not certified" with the reason, design still works
    # (a narrow domain: the solver-free checks do not settle it, every mismatched
    # loop A_r - B_r K_s is stable)
    r = cli("design", small(tmp_path, tp__domain=[1.0, 4.0]), "--json",
            env={"PYTHONPATH": f"{stub}:{ROOT}"})
    assert r.returncode == 0
    assert "tpgen[lmi]" in json.loads(r.stdout)["certificate"]["continuous"]["reason"]
