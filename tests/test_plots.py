"""tpgen.report.plots and `tpgen plot`: every published figure is written as a valid
PNG of its stated size, deterministic, and the data each one plots has the property
the paper's figure shows; without matplotlib the command is one line, exit 2."""

import dataclasses
import os
import shutil
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest

import tpgen.cli
from tpgen.codegen.manifest import Module
from tpgen.errors import InputError
from tpgen.model.config import PRESETS, config_from_dict
from tpgen.report import plots
from tpgen.report.report import find_module
from tpgen.verify.sil import run_sil

from .conftest import ROOT

PRESET = PRESETS["dc-servo"]


def png_info(data: bytes) -> dict:
    """Parse a PNG: signature, every chunk's CRC, IHDR size; the chunk types; the
    decompressed image data has the length IHDR implies (RGBA, 8 bit)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG signature"
    pos, chunks, idat = 8, [], b""
    while pos < len(data):
        n, = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        crc, = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        assert zlib.crc32(kind + body) == crc, f"bad CRC in chunk {kind!r}"
        chunks.append((kind, body))
        if kind == b"IDAT":
            idat += body
        pos += 12 + n
    assert chunks[0][0] == b"IHDR" and chunks[-1][0] == b"IEND"
    w, h, depth, color = struct.unpack(">IIBB", chunks[0][1][:10])
    channels = {6: 4, 2: 3}[color]
    assert depth == 8 and len(zlib.decompress(idat)) == h * (1 + w * channels * depth // 8)
    return {"width": w, "height": h, "kinds": [k for k, _ in chunks],
            "text": [b for k, b in chunks if k in (b"tEXt", b"iTXt", b"zTXt")]}


@pytest.fixture(scope="module")
def sil(dsp_dir):
    return run_sil(dsp_dir, case="nm-tp", duration=plots.SIL_DURATION)


@pytest.fixture(scope="module")
def drawn(preset, dsp_dir, sil, tmp_path_factory):
    out = tmp_path_factory.mktemp("plots")
    ps = plots.plot_all(preset, out, module=Module.from_dir(dsp_dir, target="dsp"), sil=sil)
    return out, {p.name: p for p in ps}


def test_every_figure_is_written_as_a_png_of_its_size(drawn):
    out, ps = drawn
    assert set(ps) == set(plots.FILES)            # the six figures and the fixed-point one
    assert sorted(os.listdir(out)) == sorted(plots.FILES.values())
    for name, p in ps.items():
        assert p.path == out / plots.FILES[name]
        data = p.path.read_bytes()
        assert data == p.png and len(data) > 10_000
        info = png_info(data)
        w, h = (round(v * plots.DPI) for v in plots.SIZES[name])
        assert (info["width"], info["height"]) == (w, h) == (p.width, p.height), name
        # no timestamp, no software version: the same input gives the same bytes
        assert b"tIME" not in info["kinds"]
        assert not any(b"Software" in t or b"atplotlib" in t for t in info["text"]), name


def test_the_same_input_gives_byte_identical_files(preset, tmp_path):
    # in another process with another hash seed, from a user matplotlibrc that changes
    # the style: the bytes are those of this process
    (tmp_path / "matplotlibrc").write_text("lines.linewidth: 7\naxes.facecolor: black\n")
    code = ("import sys; from tpgen.model.config import load_config; "
            "from tpgen.report import plots; c = load_config('dc-servo'); "
            "plots.plot_friction_models(c, sys.argv[1] + '/a.png'); "
            "plots.plot_stribeck(c, sys.argv[1] + '/b.png')")
    env = dict(os.environ, PYTHONHASHSEED="123", MPLCONFIGDIR=str(tmp_path),
               PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=env,
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "a.png").read_bytes() == plots.plot_friction_models(preset.cfg).png
    assert (tmp_path / "b.png").read_bytes() == plots.plot_stribeck(preset.cfg).png


def test_fig1_friction_models(drawn):
    p = drawn[1]["friction_models"]
    d = p.data
    w = d["omega"]
    Fc, Fs, Fv = PRESET["friction"]["Fc"], PRESET["friction"]["Fs"], PRESET["friction"]["Fv"]
    assert (d["Fc"], d["Fs"], d["Fv"]) == (Fc, Fs, Fv)
    assert np.all(w != 0) and w.min() == -4.0 and w.max() == 4.0
    # a) Coulomb: exactly ±Fc, the sign of the velocity
    assert np.all(d["coulomb"][w > 0] == Fc) and np.all(d["coulomb"][w < 0] == -Fc)
    # b) Coulomb + viscous; c) the same off zero, any torque up to Fs at rest
    np.testing.assert_allclose(d["coulomb_viscous"], Fc * np.sign(w) + Fv * w, rtol=1e-15)
    np.testing.assert_array_equal(d["static"], d["coulomb_viscous"])
    assert d["static_at_rest"] == (-Fs, Fs)
    # d) Stribeck (Lorentzian, exact sign): Fs at rest, down to ~Fc within a few ws
    ws = PRESET["friction"]["ws"]
    zw, zy = d["zoom_omega"], d["zoom_stribeck"]
    assert d["zoom"] == pytest.approx(8 * ws)
    assert zy[zw > 0][0] == pytest.approx(Fs, rel=1e-3)
    assert zy[zw > 0][-1] < Fc + 0.02 * (Fs - Fc) + Fv * 8 * ws
    np.testing.assert_allclose(zy, -zy[::-1], rtol=1e-14)            # odd


def test_fig5_stribeck_curve_peaks_at_Fs_near_zero(drawn):
    d = drawn[1]["stribeck"].data
    Fs, Fc = d["Fs"], d["Fc"]
    zw, ze = d["zoom_omega"], d["zoom_exact"]
    pos = zw > 0
    # the exact-sign curve near zero: its maximum is at the smallest |omega|, equal to Fs
    k = int(np.argmax(ze[pos]))
    assert k == 0 and ze[pos][k] == pytest.approx(Fs, rel=1e-3)
    assert ze[~pos].min() == pytest.approx(-Fs, rel=1e-3)
    # a peak, not a plateau: it falls to the Coulomb level within the zoom
    assert ze[pos][-1] < Fc + 0.1 * (Fs - Fc) + 1.35 * d["zoom"]
    # the simulated curve (smooth sign, k = 500) is continuous through 0 and never
    # reaches Fs for the preset (ws = 0.00155 rad/s is narrower than 2/k = 0.004 rad/s)
    zs = d["zoom_simulated"]
    assert d["sign_gain"] == 500.0 and abs(zs[np.argmin(np.abs(zw))]) < 0.1
    assert np.max(zs) < Fs
    # the full curve: odd, and the viscous term dominates at the ends
    assert d["exact"][-1] == pytest.approx(Fc + (Fs - Fc) / (1 + (4 / 0.00155) ** 2)
                                           + PRESET["friction"]["Fv"] * 4)


def test_fig6_weights_are_convex_at_every_velocity(drawn, preset):
    d = drawn[1]["weights_velocity"].data
    W, w = d["weights"], d["omega"]
    np.testing.assert_array_equal(w, preset.model.grid[0])
    assert W.shape == (1370, 2)
    assert np.all(W >= 0.0)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    # the published shape: vertex 1 (a22 = -20.2) at high speed, vertex 2 near zero
    assert W[0, 0] == pytest.approx(1.0) and W[-1, 0] == pytest.approx(1.0)
    assert W[684, 1] == pytest.approx(1.0) and W[685, 1] == pytest.approx(1.0)
    assert 0.0 < d["zoom"] < 0.1


def test_fig7_the_voltage_curve_is_the_input_over_5(drawn):
    d = drawn[1]["open_loop"].data
    t, u = d["t"], d["u"]
    np.testing.assert_array_equal(d["u_over_5"], u / 5.0)
    # the input of [simulation]: 12 V, 0.5 Hz, no offset, held per sample
    np.testing.assert_allclose(u, 12.0 * np.sin(2 * np.pi * 0.5 * t), atol=1e-12)
    assert t[-1] == pytest.approx(8.0) and t.size == 160_001
    # the motor sticks near the zero crossings of u and follows it in between
    assert 1.5 < np.max(np.abs(d["omega"])) < 2.4


def test_fig8_nm_tp_ends_closer_than_nm_lf(drawn):
    d = drawn[1]["closed_loop"].data
    ft = d["final_theta"]
    # as published: NM-TP removes most of NM-LF's steady-state error
    assert abs(ft["nm-tp"]) < abs(ft["nm-lf"])
    assert abs(ft["lm-lf"]) < abs(ft["nm-tp"])
    assert ft["nm-lf"] == pytest.approx(-0.0140, rel=0.02)
    assert ft["nm-tp"] == pytest.approx(-0.0023, rel=0.05)
    for c in ("lm-lf", "nm-lf", "nm-tp"):
        assert d[c]["theta"][0] == -0.1 and d[c]["theta"][-1] == ft[c]
        assert d[c]["t"][-1] == pytest.approx(8.0)


def test_fig9_weights_over_time_are_convex(drawn, preset):
    d = drawn[1]["weights_time"].data
    W = d["weights"]
    assert W.shape == (d["t"].size, 2) and d["t"].size == 160_001
    assert np.all((W >= 0.0) & (W <= 1.0))
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    # they are the weights at the run's velocity (and the run is Fig. 8's NM-TP run)
    np.testing.assert_array_equal(d["omega"], drawn[1]["closed_loop"].data["nm-tp"]["omega"])
    k = 40_000
    np.testing.assert_allclose(W[k], preset.model.weight([d["omega"][k]])[0], atol=1e-15)
    assert W[-1, 1] > 0.99          # at standstill the low-speed vertex takes over


def test_fixed_point_error_stays_within_du_bound(drawn, sil, manifest):
    d = drawn[1]["fixed_point_error"].data
    du = d["du"]
    assert du.size == sil.steps == 20_000
    assert d["du_bound"] == manifest["du_bound"]
    assert np.max(du) <= d["du_bound"]
    # the error is real (the C is not compared with itself) and as SIL measured it
    assert np.max(du) > 0 and d["max_du"] == pytest.approx(sil.max_du_v, rel=1e-12)
    assert d["lsb"] == 2.0 ** -manifest["output"]["frac_bits"]
    # the default weight_tol (1e-3, a 204-byte table): 453 LSB = 6.9 mV at most along the
    # run, a tenth of du_bound (the 396-byte table of before gave under 1 LSB)
    assert np.max(du) < 0.2 * d["du_bound"]


def test_the_fixed_point_figure_refuses_an_integral_module(dsp_dir):
    m = Module.from_dir(dsp_dir, target="dsp")
    z = dict(m.inputs[0].to_dict(), name="integral", unit="rad s")
    fake = dataclasses.replace(m, raw={**m.to_dict(), "integrator": z})
    assert fake.integral and not m.integral
    with pytest.raises(InputError, match="integral action"):
        plots.plot_fixed_point_error(fake)


def test_find_module_refuses_a_module_of_another_config(preset, dsp_dir, tmp_path):
    assert find_module(preset.cfg, dsp_dir).name == "dc_servo"
    other = config_from_dict({**PRESET, "control": {**PRESET["control"],
                                                    "poles": [-2.0, -1750.0, -2500.0]}})
    with pytest.raises(InputError, match=r"--module: .* another config"):
        find_module(other, dsp_dir)
    assert find_module(preset.cfg, root=tmp_path) is None     # no build/<name>: no module


def test_cli_plot_writes_every_figure_with_the_default_module(dsp_dir, tmp_path, monkeypatch,
                                                              capsys):
    monkeypatch.chdir(tmp_path)
    shutil.copytree(dsp_dir, tmp_path / "build" / "dc_servo")     # the default dsp folder
    assert tpgen.cli.main(["plot"]) == 0
    out, err = capsys.readouterr()
    files = sorted(os.listdir(tmp_path / "build" / "dc_servo_plots"))
    assert files == sorted(plots.FILES.values())
    assert len(out.splitlines()) == 7 and "fixed_point_error.png (800x500 px" in out
    assert err == ""


@pytest.mark.parametrize("command", ["plot", "report"])
def test_without_matplotlib_exit_2_one_line(command, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)      # `import matplotlib` fails
    monkeypatch.chdir(tmp_path)
    assert tpgen.cli.main([command, "-o", str(tmp_path / "out")]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == f"tpgen: error: {command}: matplotlib not installed: pip install tpgen[plot]\n"
    assert os.listdir(tmp_path) == []                          # nothing written


def test_cli_plot_bad_input_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    f = tmp_path / "file"
    f.write_text("x")
    for argv, want in ((["plot", "-o", str(f)], f"-o: {f} is a file, not a folder"),
                       (["plot", "--module", str(tmp_path)], "no manifest.json"),
                       (["plot", "-o", ""], "the path is empty")):
        assert tpgen.cli.main(argv) == 2
        out, err = capsys.readouterr()
        assert out == "" and err.count("\n") == 1 and want in err, (argv, err)
