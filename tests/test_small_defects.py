"""The smaller defects of issue 10, item 5: what tp.keep counts, the orthonormal basis
refused by the config, the default module folder of sil/firmware/pil, the preset's
name dc_servo."""

import copy
import json
import shutil

import pytest

from tests.conftest import ROOT, toml_of
from tpgen.errors import ConfigError
from tpgen.model.config import PRESETS, config_from_dict, load_config


def _raw(**tp):
    raw = copy.deepcopy(PRESETS["dc-servo"])
    raw["tp"].update(tp)
    for k, v in tp.items():
        if v is None:
            raw["tp"].pop(k)
    return raw


def _config(tmp_path, raw, name="c.toml"):
    p = tmp_path / name
    p.write_text(toml_of(raw))
    return p


def _one_error_line(r, key):
    assert r.returncode == 2, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"tpgen: error: {key}: "), r.stderr
    assert r.stdout == "" and "Traceback" not in r.stderr
    return lines[0]


# -- tp.keep: nonzero singular values kept, vertices of the hull ---------------------

def test_keep_1_says_it_gives_2_vertices(cli, tmp_path):
    p = _config(tmp_path, _raw(tol=None, keep=1))
    r = cli("design", p)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("singular values:"))
    assert "(2 nonzero of 12; kept 1 -> 2 vertices: the convex hull adds the constant" in line
    rows = [ln for ln in r.stdout.splitlines() if ln.split()[:1] in (["1"], ["2"], ["3"])]
    assert len(rows) == 2                        # the two vertices it says
    rep = json.loads(cli("design", p, "--json").stdout)
    assert rep["ranks"] == [1] and rep["vertices_per_mode"] == [2]
    assert len(rep["vertices"]) == 2 and rep["nonzero_singular_values"] == [2]


def test_preset_json_lists_12_singular_values_of_which_2_nonzero(cli):
    rep = json.loads(cli("design", "--json").stdout)
    sv = rep["singular_values"][0]
    assert len(sv) == 12 and sum(s > 0 for s in sv) == 2
    assert rep["nonzero_singular_values"] == [2] and rep["vertices_per_mode"] == [2]


def test_keep_3_names_the_nonzero_count_and_the_listed_count(cli, tmp_path):
    line = _one_error_line(cli("design", _config(tmp_path, _raw(tol=None, keep=3))),
                           "tp.keep")
    assert "2 nonzero singular values (of the 12 listed, the rest are 0)" in line
    assert "at most 2" in line and "vertices" in line


def test_keep_2_is_the_preset():
    from tpgen.pipeline import design_servo
    m = design_servo(config_from_dict(_raw(tol=None, keep=2))).model
    assert m.ranks == (2,) and m.vertices.shape[0] == 2


# -- orthonormal: the library's, not a config's ---------------------------------------

def test_config_refuses_orthonormal_naming_the_library():
    with pytest.raises(ConfigError) as e:
        config_from_dict(_raw(hull="orthonormal"))
    assert e.value.key == "tp.hull"
    assert 'tpgen.tp.transform(..., hull="orthonormal")' in e.value.message
    with pytest.raises(ConfigError) as e:
        config_from_dict(_raw(hull="nope"))
    assert "orthonormal" not in e.value.message
    assert "snnn, cno, ino, rno, auto" in e.value.message


@pytest.mark.parametrize("command", [["design"], ["emit", "--target", "host"],
                                     ["simulate", "--case", "nm-tp"]])
def test_every_command_refuses_orthonormal_in_one_line(cli, tmp_path, command):
    p = _config(tmp_path, _raw(hull="orthonormal"))
    line = _one_error_line(cli(command[0], p, *command[1:]), "tp.hull")
    assert "only for the library" in line


def test_the_library_still_offers_orthonormal():
    import numpy as np
    from tpgen.tp.transform import transform

    def S(p):
        return np.array([[np.sin(p[0]), 1.0]])
    m = transform(S, [(-1, 1)], [21], hull="orthonormal")
    assert m.hull == "orthonormal"


# -- DIR default: the only dsp module under build/ ------------------------------------

@pytest.fixture(scope="module")
def small_dsp(tmp_path_factory):
    from tpgen.model.config import load_config
    from tpgen.pipeline import design_servo, emit_servo
    d = tmp_path_factory.mktemp("small") / "small_servo"
    emit_servo(design_servo(load_config(ROOT / "examples" / "small_servo.toml")), "dsp", d)
    return d


def test_sil_defaults_to_the_only_dsp_module(cli, tmp_path, small_dsp):
    shutil.copytree(small_dsp, tmp_path / "build" / "small_servo")
    (tmp_path / "build" / "small_servo_fw").mkdir()          # no manifest: not a module
    (tmp_path / "build" / "notes").mkdir()
    (tmp_path / "build" / "notes" / "manifest.json").write_text("[1, 2")   # not one either
    r = cli("sil", "--duration", "0.01", "--json", cwd=tmp_path)
    assert r.returncode == 1, r.stderr          # 10 ms cannot settle: inconclusive
    s = json.loads(r.stdout)
    assert s["module"] == "small_servo" and s["verdict"] == "inconclusive"


def test_two_modules_fall_back_to_dc_servo(cli, tmp_path, small_dsp, dsp_dir):
    shutil.copytree(small_dsp, tmp_path / "build" / "small_servo")
    shutil.copytree(dsp_dir, tmp_path / "build" / "dc_servo")
    r = cli("sil", "--duration", "0.01", "--json", cwd=tmp_path)
    assert r.returncode == 1, r.stderr          # 10 ms cannot settle: inconclusive
    s = json.loads(r.stdout)
    assert s["module"] == "dc_servo" and s["verdict"] == "inconclusive"


def test_two_modules_without_dc_servo_are_listed(cli, tmp_path, small_dsp):
    shutil.copytree(small_dsp, tmp_path / "build" / "small_servo")
    shutil.copytree(small_dsp, tmp_path / "build" / "other")
    for command in ("sil", "firmware", "pil"):
        line = _one_error_line(cli(command, cwd=tmp_path), "DIR")
        assert "2 dsp modules under build/" in line
        assert "build/other" in line and "build/small_servo" in line


@pytest.mark.parametrize("command", ["sil", "firmware", "pil"])
def test_no_module_at_all(cli, tmp_path, command):
    line = _one_error_line(cli(command, cwd=tmp_path), "DIR")
    assert "no dsp module under build/" in line


# -- the preset's name ----------------------------------------------------------------

def test_preset_answers_to_dc_servo_too(cli, tmp_path):
    a, b = load_config("dc_servo"), load_config("dc-servo")
    assert a.raw == b.raw and a.sha256() == b.sha256()
    r = cli("design", "dc_servo", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["model"]["name"] == "dc_servo"


def test_a_file_named_dc_servo_is_read_as_a_file(cli, tmp_path):
    (tmp_path / "dc_servo").write_text("not = [toml")
    line = _one_error_line(cli("design", "dc_servo", cwd=tmp_path), "dc_servo")
    assert "not valid TOML" in line
