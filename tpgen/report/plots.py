"""Report stage: the published figures of the servo example as PNG files.

One function per figure. Each draws the figure with matplotlib's Agg canvas (no pyplot,
no display, no global state), returns a :class:`Plot` that holds the PNG bytes and the
data it plotted (so tests can check properties of the data, not pixels), and writes the
PNG when it is given a path.

=================================  =========================================  ==========
function                           figure (paper)                             file
=================================  =========================================  ==========
:func:`plot_friction_models`       Fig. 1 a–d: Coulomb; Coulomb + viscous;    fig1_friction_models.png
                                   static friction (discontinuous); Stribeck
:func:`plot_stribeck`              Fig. 5: the config's Stribeck curve        fig5_stribeck.png
:func:`plot_weights_velocity`      Fig. 6: weighting functions against ω      fig6_weights_velocity.png
:func:`plot_open_loop`             Fig. 7: open-loop ω and u/5                fig7_open_loop.png
:func:`plot_closed_loop`           Fig. 8: θ and ω of LM-LF, NM-LF, NM-TP     fig8_closed_loop.png
:func:`plot_weights_time`          Fig. 9: the weights along the NM-TP run    fig9_weights_time.png
:func:`plot_fixed_point_error`     |u_C − u_float| along a SIL run, with      fixed_point_error.png
                                   the proven bound ``du_bound``
=================================  =========================================  ==========

The simulations are :func:`tpgen.control.simulate.run_case`, sampled at the config's
sample time (the loop the generated C runs). Output is deterministic: fixed size and
DPI, matplotlib's default style whatever the user's matplotlibrc says, and PNG metadata
without the software version, so the same input gives byte-identical files.

matplotlib is the optional extra ``tpgen[plot]``; it is imported when a figure is
drawn, and :func:`require_matplotlib` turns its absence into one :class:`InputError`.
"""

from __future__ import annotations

import functools
import io
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..codegen.manifest import Module
from ..control.design import Designed
from ..control.simulate import SimResult, run_case
from ..errors import InputError
from ..model.config import Config
from ..model.friction import Friction, friction_torque
from ..util import write_output
from ..verify.sil import SilResult, float_control_batch, run_sil

__all__ = ["Plot", "DPI", "SIZES", "FILES", "SIL_DURATION", "require_matplotlib",
           "closed_loop_runs", "plot_friction_models", "plot_stribeck",
           "plot_weights_velocity", "plot_open_loop", "plot_closed_loop",
           "plot_weights_time", "plot_fixed_point_error", "plot_all", "zoom_halfwidth"]

DPI = 100
#: figure name -> (width, height) in inches; at :data:`DPI` the PNG is 100 px per inch
SIZES = {"friction_models": (10.0, 7.5), "stribeck": (8.0, 5.0),
         "weights_velocity": (8.0, 5.0), "open_loop": (8.0, 5.0),
         "closed_loop": (8.0, 7.0), "weights_time": (8.0, 5.0),
         "fixed_point_error": (8.0, 5.0)}
#: figure name -> file name
FILES = {"friction_models": "fig1_friction_models.png", "stribeck": "fig5_stribeck.png",
         "weights_velocity": "fig6_weights_velocity.png", "open_loop": "fig7_open_loop.png",
         "closed_loop": "fig8_closed_loop.png", "weights_time": "fig9_weights_time.png",
         "fixed_point_error": "fixed_point_error.png"}
SIL_DURATION = 1.0          # s: the SIL run of the fixed-point figure (and the report)
CLOSED_LOOP_CASES = ("lm-lf", "nm-lf", "nm-tp")
_CASE_LABELS = {"lm-lf": "LM-LF (linear model, linear feedback)",
                "nm-lf": "NM-LF (nonlinear model, linear feedback)",
                "nm-tp": "NM-TP (nonlinear model, TP feedback)"}
_INSTALL = "matplotlib not installed: pip install tpgen[plot]"


@dataclass
class Plot:
    """One drawn figure.

    Attributes
    ----------
    name : str
        Key of :data:`SIZES` and :data:`FILES`.
    title : str
    caption : str
        What is drawn, with the figure's numbers (the report prints it).
    png : bytes
        The PNG file.
    width, height : int
        Its size in pixels.
    data : dict
        The arrays and numbers the figure shows (numpy arrays, floats).
    path : Path or None
        Where it was written (None: not written).
    """

    name: str
    title: str
    caption: str
    png: bytes
    width: int
    height: int
    data: dict = field(repr=False)
    path: Path | None = None


def require_matplotlib(key: str = "plot") -> None:
    """Raise :class:`InputError` (``key: matplotlib not installed: pip install
    tpgen[plot]``) when matplotlib cannot be imported."""
    _mpl(key)


def _mpl(key: str = "plot"):
    """The matplotlib pieces every figure needs: (Figure, FigureCanvasAgg, style)."""
    try:
        import matplotlib
        import matplotlib.style
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise InputError(key, _INSTALL) from None
    return Figure, FigureCanvasAgg, matplotlib.style


def _default_style(fn):
    """Run a figure function in matplotlib's default style (whatever the user's
    matplotlibrc says: the same input gives the same bytes)."""
    @functools.wraps(fn)
    def styled(*args, **kwargs):
        _, _, style = _mpl()
        with style.context("default"):
            return fn(*args, **kwargs)
    return styled


def _new_figure(name: str, nrows: int = 1, ncols: int = 1):
    """A figure of :data:`SIZES` ``[name]`` with its axes (a 2-D array)."""
    Figure, Canvas, _ = _mpl()
    fig = Figure(figsize=SIZES[name], dpi=DPI, layout="constrained")
    Canvas(fig)
    return fig, fig.subplots(nrows, ncols, squeeze=False)


def _finish(fig, name: str, title: str, caption: str, data: dict,
            out: str | os.PathLike[str] | None) -> Plot:
    """Render ``fig`` to PNG bytes (no metadata that changes between runs), write them to
    ``out`` atomically when given."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    png = buf.getvalue()
    w, h = (int(round(v * DPI)) for v in SIZES[name])
    path = None
    if out is not None:
        path = Path(out)
        write_output(path, png, key="-o")
    return Plot(name=name, title=title, caption=caption, png=png, width=w, height=h,
                data=data, path=path)


def _style_axes(ax, xlabel: str, ylabel: str, title: str | None = None) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize="medium")
    ax.grid(True, color="0.88", linewidth=0.6)
    ax.axhline(0.0, color="0.6", linewidth=0.6, zorder=0)


def _inset(ax, xlim: tuple[float, float], bounds=(0.58, 0.08, 0.38, 0.38)):
    """A zoomed inset of ``ax`` over ``xlim``, framed and linked to its region."""
    axins = ax.inset_axes(list(bounds))
    axins.set_xlim(*xlim)
    axins.grid(True, color="0.9", linewidth=0.5)
    axins.tick_params(labelsize="x-small")
    axins.locator_params(axis="x", nbins=4)
    return axins


def _link_inset(ax, axins) -> None:
    ax.indicate_inset_zoom(axins, edgecolor="0.45")


def zoom_halfwidth(cfg: Config) -> float | None:
    """Half-width of the zoom around ω = 0 [rad/s] (the insets of Fig. 5 and 6), or None
    when the TP domain does not contain 0.

    Ten times the distance from 0 at which the equivalent viscosity p(ω) has fallen
    halfway from its value at 0 towards its value at the nearer end of the domain (the
    width of the friction peak), at least eight grid cells, at most the domain's half.
    """
    a, b = cfg.tp.domain
    if not a < 0.0 < b:
        return None
    end = min(-a, b)
    w = np.geomspace(end * 1e-9, end, 4001)
    p = np.asarray(cfg.servo.p(w), dtype=float)
    pe = p[-1]
    half = 0.5 * abs(p[0] - pe)
    c = float(w[np.argmax(np.abs(p - pe) <= half)]) if half > 0 else end
    cell = (b - a) / max(cfg.tp.points - 1, 1)
    return float(min(end, max(10.0 * c, 8.0 * cell)))


# -- Fig. 1 -----------------------------------------------------------------------------

@_default_style
def plot_friction_models(cfg: Config, out: str | os.PathLike[str] | None = None) -> Plot:
    """Fig. 1 a–d: the friction models of section 2 with the config's parameters.

    a) Coulomb, τ = Fc sgn(ω) (eq. 1); b) Coulomb and viscous, τ = Fc sgn(ω) + Fv ω
    (eq. 5 with δ = 1); c) with static friction at rest: for ω ≠ 0 as b), at ω = 0 any
    torque in [−Fs, Fs] (eq. 3, the discontinuous model); d) the Stribeck curve of the
    config's model (eq. 6 or 7; Lorentzian when the config's model is not a Stribeck
    model), with a zoomed inset over a few Stribeck velocities. The exact sign is used
    throughout (these are the ideal models); τ is the friction torque that opposes
    motion, the paper's −F_f. Velocities span the TP domain.

    Returns
    -------
    Plot
        ``data``: ``omega`` (ω ≠ 0 only), ``coulomb``, ``coulomb_viscous``, ``static``
        (as b) off zero) with ``static_at_rest`` = (−Fs, Fs), ``stribeck``, and the
        parameters ``Fc``, ``Fs``, ``Fv``, ``ws``, ``stribeck_model``; ``zoom`` the
        inset's half-width.
    """
    fr = cfg.servo.friction
    Fc, Fv, ws = fr.Fc, fr.Fv, fr.ws
    Fs = max(fr.Fs, fr.Fc)
    wmax = max(abs(v) for v in cfg.tp.domain)
    half = np.linspace(0.0, wmax, 2001)[1:]
    omega = np.concatenate([-half[::-1], half])          # no ω = 0: it is set-valued
    smodel = fr.model if fr.model.startswith("stribeck") else "stribeck-lorentz"
    curves = {
        "coulomb": friction_torque(Friction("coulomb", Fc=Fc, sign_gain=None), omega),
        "coulomb_viscous": friction_torque(Friction("coulomb-viscous", Fc=Fc, Fv=Fv,
                                                    sign_gain=None), omega),
        "stribeck": friction_torque(Friction(smodel, Fc=Fc, Fs=Fs, Fv=Fv, ws=ws,
                                             delta=fr.delta, sign_gain=None), omega),
    }
    curves["static"] = curves["coulomb_viscous"]
    fig, axes = _new_figure("friction_models", 2, 2)
    xl, yl = "velocity ω [rad/s]", "friction torque τ_f [N m]"
    titles = {"coulomb": "a) Coulomb friction",
              "coulomb_viscous": "b) Coulomb and viscous friction",
              "static": "c) static friction at rest (discontinuous)",
              "stribeck": f"d) Stribeck curve ({smodel})"}
    zoom = min(wmax, 8.0 * ws)
    labels = {"coulomb": f"τ_f = Fc sgn(ω), Fc = {Fc:.4g} N m",
              "coulomb_viscous": f"Fc sgn(ω) + Fv ω, Fv = {Fv:.4g} N m s/rad",
              "static": "Fc sgn(ω) + Fv ω for ω ≠ 0",
              "stribeck": f"Fs = {Fs:.4g} N m, ωs = {ws:.4g} rad/s"}
    neg, pos = omega < 0, omega > 0
    for ax, key in zip(axes.ravel(), ("coulomb", "coulomb_viscous", "static", "stribeck")):
        y = curves[key]
        ax.plot(omega[neg], y[neg], color="C0", label=labels[key])
        ax.plot(omega[pos], y[pos], color="C0")
        if key == "static":
            ax.plot([0.0, 0.0], [-Fs, Fs], color="C3", linewidth=2.0,
                    label="at rest: any |τ_f| ≤ Fs")
        else:                            # the jump at ω = 0, dotted
            ax.plot([0.0, 0.0], [y[neg][-1], y[pos][0]], color="C0", linestyle=":",
                    linewidth=0.8)
        _style_axes(ax, xl, yl, titles[key])
        ax.legend(loc="upper left", fontsize="small")
    ax = axes[1, 1]
    axins = _inset(ax, (-zoom, zoom))
    zw = np.concatenate([-np.linspace(0, zoom, 401)[1:][::-1], np.linspace(0, zoom, 401)[1:]])
    zy = friction_torque(Friction(smodel, Fc=Fc, Fs=Fs, Fv=Fv, ws=ws, delta=fr.delta,
                                  sign_gain=None), zw)
    axins.plot(zw[zw < 0], zy[zw < 0], color="C0")
    axins.plot(zw[zw > 0], zy[zw > 0], color="C0")
    axins.set_ylim(-1.15 * Fs, 1.15 * Fs)
    axins.set_title(f"|ω| ≤ {zoom:.3g} rad/s", fontsize="x-small")
    _link_inset(ax, axins)
    data = {"omega": omega, **curves, "static_at_rest": (-Fs, Fs), "Fc": Fc, "Fs": Fs,
            "Fv": Fv, "ws": ws, "stribeck_model": smodel, "zoom": zoom,
            "zoom_omega": zw, "zoom_stribeck": zy}
    caption = (f"The friction models of section 2 with the parameters of "
               f"{cfg.name} (Fc = {Fc:.6g} N m, Fs = {Fs:.6g} N m, Fv = {Fv:.6g} N m s/rad, "
               f"ωs = {ws:.6g} rad/s), exact sign; τ_f opposes the motion. The inset of d) "
               f"shows |ω| ≤ {zoom:.3g} rad/s, where the Stribeck term acts.")
    return _finish(fig, "friction_models", "Friction models (Fig. 1 a–d)", caption, data, out)


# -- Fig. 5 -----------------------------------------------------------------------------

@_default_style
def plot_stribeck(cfg: Config, out: str | os.PathLike[str] | None = None) -> Plot:
    """Fig. 5: the config's friction curve τ_f(ω) over the TP domain.

    Two curves: the model with the exact sign (the Stribeck curve proper: τ_f → ±Fs as
    ω → 0±) and as simulated, with the config's sign (the smooth sign of eq. 15,
    sgn(ω) ≈ tanh(kω/2), for the preset). The inset zooms on |ω| ≤
    :func:`zoom_halfwidth`.

    Returns
    -------
    Plot
        ``data``: ``omega``, ``exact``, ``simulated`` (full range), ``zoom_omega``,
        ``zoom_exact``, ``zoom_simulated`` (the inset, ω ≠ 0), ``Fc``, ``Fs``, ``zoom``,
        ``sign_gain``.
    """
    fr = cfg.servo.friction
    exact = replace(fr, sign_gain=None)
    a, b = cfg.tp.domain
    omega = np.linspace(a, b, 4001)
    omega = omega[omega != 0.0]
    zoom = zoom_halfwidth(cfg)
    zh = (zoom if zoom is not None else 0.05 * (b - a))
    zw = np.linspace(-zh, zh, 2002)                      # even: no ω = 0
    curves = {"exact": friction_torque(exact, omega), "simulated": friction_torque(fr, omega),
              "zoom_exact": friction_torque(exact, zw), "zoom_simulated": friction_torque(fr, zw)}
    fig, axes = _new_figure("stribeck")
    ax = axes[0, 0]
    sim_label = ("as simulated: exact sign" if fr.sign_gain is None else
                 f"as simulated: smooth sign tanh(kω/2), k = {fr.sign_gain:g} s/rad")
    neg, pos = omega < 0, omega > 0
    ax.plot(omega[neg], curves["exact"][neg], color="C0", label=f"{fr.model}, exact sign")
    ax.plot(omega[pos], curves["exact"][pos], color="C0")
    ax.plot(omega, curves["simulated"], color="C1", linestyle="--", label=sim_label)
    _style_axes(ax, "velocity ω [rad/s]", "friction torque τ_f [N m]",
                f"Stribeck curve of {cfg.name}")
    ax.legend(loc="upper left", fontsize="small")
    axins = _inset(ax, (-zh, zh))
    zn, zp = zw < 0, zw > 0
    axins.plot(zw[zn], curves["zoom_exact"][zn], color="C0")
    axins.plot(zw[zp], curves["zoom_exact"][zp], color="C0")
    axins.plot(zw, curves["zoom_simulated"], color="C1", linestyle="--")
    for s in (-1, 1):
        axins.axhline(s * fr.Fs, color="C3", linewidth=0.6, linestyle=":")
    top = 1.15 * max(fr.Fs, float(np.max(np.abs(curves["zoom_exact"]))))
    axins.set_ylim(-top, top)
    axins.set_title(f"|ω| ≤ {zh:.3g} rad/s (dotted: ±Fs)", fontsize="x-small")
    _link_inset(ax, axins)
    data = {"omega": omega, **curves, "zoom_omega": zw, "Fc": fr.Fc, "Fs": fr.Fs,
            "zoom": zh, "sign_gain": fr.sign_gain}
    peak_sim = float(np.max(curves["zoom_simulated"]))
    caption = (f"Friction torque of {cfg.name} ({fr.model}) against velocity. The "
               f"exact-sign curve rises to Fs = {fr.Fs:.6g} N m as ω → 0; the simulated "
               f"curve ({sim_label.split(': ', 1)[1]}) reaches {peak_sim:.4g} N m within "
               f"|ω| ≤ {zh:.3g} rad/s (inset).")
    return _finish(fig, "stribeck", "Stribeck curve (Fig. 5)", caption, data, out)


# -- Fig. 6 -----------------------------------------------------------------------------

@_default_style
def plot_weights_velocity(d: Designed, out: str | os.PathLike[str] | None = None) -> Plot:
    """Fig. 6: the weighting functions w_r(ω) of the TP model against velocity.

    The weights are piecewise linear between the transform's grid points
    (:meth:`tpgen.tp.transform.TPModel.weights_batch`), so they are drawn through the
    grid points; the inset zooms on |ω| ≤ :func:`zoom_halfwidth`.

    Returns
    -------
    Plot
        ``data``: ``omega`` (the grid), ``weights`` (points, vertices), ``zoom``.
    """
    m = d.model
    omega = np.asarray(m.grid[0], dtype=float)
    W = m.weights_batch(omega[:, None])[0]
    fig, axes = _new_figure("weights_velocity")
    ax = axes[0, 0]
    V = m.vertices.reshape((-1,) + m.vertices.shape[-2:])
    for r in range(W.shape[1]):
        ax.plot(omega, W[:, r], color=f"C{r}", marker=".", markersize=2,
                label=f"w{r + 1}(ω): vertex {r + 1}, a22 = {V[r][1, 1]:.6g} 1/s")
    _style_axes(ax, "velocity ω [rad/s]", "weight w_r [–]",
                f"Weighting functions of {d.cfg.name} (hull {m.hull}, "
                f"{omega.size} grid points)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(loc="center left", fontsize="small")
    zoom = zoom_halfwidth(d.cfg)
    if zoom is not None:
        axins = _inset(ax, (-zoom, zoom), bounds=(0.6, 0.3, 0.36, 0.4))
        zm = np.abs(omega) <= zoom
        for r in range(W.shape[1]):
            axins.plot(omega[zm], W[zm, r], color=f"C{r}", marker=".", markersize=3)
        axins.set_ylim(-0.05, 1.05)
        axins.set_title(f"|ω| ≤ {zoom:.3g} rad/s", fontsize="x-small")
        _link_inset(ax, axins)
    caption = (f"The {W.shape[1]} weighting functions of the TP model against "
               f"velocity, on the transform grid ({omega.size} points on "
               f"[{m.domain[0][0]:g}, {m.domain[0][1]:g}] rad/s); vertex 1 dominates at "
               f"high speed, vertex {W.shape[1]} near standstill"
               + (f" (inset: |ω| ≤ {zoom:.3g} rad/s)." if zoom is not None else "."))
    return _finish(fig, "weights_velocity", "Weighting functions (Fig. 6)", caption,
                   {"omega": omega, "weights": W, "zoom": zoom}, out)


# -- Fig. 7 -----------------------------------------------------------------------------

@_default_style
def plot_open_loop(d: Designed, run: SimResult | None = None,
                   out: str | os.PathLike[str] | None = None) -> Plot:
    """Fig. 7: the open-loop response to the sinusoidal input of ``[simulation]``:
    velocity ω(t) and the input voltage divided by 5, in one axes as published.

    Parameters
    ----------
    run : SimResult, optional
        The ``open-loop`` run (default: :func:`run_case`, sampled).

    Returns
    -------
    Plot
        ``data``: ``t``, ``omega``, ``u`` (the applied input), ``u_over_5``.
    """
    cfg = d.cfg
    if run is None:
        run = run_case(cfg, d.model, d.ctrl, "open-loop", sampled=True)
    t, w, u = run.t, run.x[:, 1], run.u
    fig, axes = _new_figure("open_loop")
    ax = axes[0, 0]
    sim = cfg.simulation
    ax.plot(t, w, color="C0", label="velocity ω [rad/s]")
    ax.plot(t, u / 5.0, color="C1", linestyle="--",
            label=f"input voltage u/5 [V] (u = {sim.offset:g} + {sim.amplitude:g} "
                  f"sin(2π·{sim.frequency:g} Hz·t) V)")
    _style_axes(ax, "time t [s]", "ω [rad/s], u/5 [V]", f"Open-loop response of {cfg.name}")
    ax.legend(loc="upper right", fontsize="small")
    caption = (f"Open-loop velocity for the sinusoidal input (amplitude "
               f"{sim.amplitude:g} V, offset {sim.offset:g} V, {sim.frequency:g} Hz, "
               f"saturated at ±{cfg.control.u_max:g} V), the voltage divided by 5 to share "
               f"the axes; sampled at {cfg.control.sample_time:g} s. Max |ω| = "
               f"{float(np.max(np.abs(w))):.4g} rad/s.")
    return _finish(fig, "open_loop", "Open-loop response (Fig. 7)", caption,
                   {"t": t, "omega": w, "u": u, "u_over_5": u / 5.0}, out)


# -- Fig. 8 -----------------------------------------------------------------------------

def closed_loop_runs(d: Designed) -> dict[str, SimResult]:
    """The sampled runs of the three published cases, ``{"lm-lf", "nm-lf", "nm-tp"}``
    (:func:`tpgen.control.simulate.run_case`, ``simulation.duration``)."""
    return {c: run_case(d.cfg, d.model, d.ctrl, c, sampled=True) for c in CLOSED_LOOP_CASES}


@_default_style
def plot_closed_loop(d: Designed, runs: dict[str, SimResult] | None = None,
                     out: str | os.PathLike[str] | None = None) -> Plot:
    """Fig. 8: θ(t) and ω(t) of the three closed-loop cases LM-LF, NM-LF and NM-TP from
    ``simulation.x0``.

    Parameters
    ----------
    runs : dict, optional
        :func:`closed_loop_runs` (computed when not given).

    Returns
    -------
    Plot
        ``data``: per case ``{"t", "theta", "omega", "u"}`` and ``final_theta`` (case →
        θ(T)).
    """
    runs = closed_loop_runs(d) if runs is None else runs
    fig, axes = _new_figure("closed_loop", 2, 1)
    a1, a2 = axes[0, 0], axes[1, 0]
    styles = {"lm-lf": ("C0", "-"), "nm-lf": ("C3", "--"), "nm-tp": ("C2", "-")}
    data: dict = {}
    for c in CLOSED_LOOP_CASES:
        r = runs[c]
        col, ls = styles[c]
        lab = f"{_CASE_LABELS[c]}: θ(T) = {r.x[-1, 0]:.3g} rad"
        a1.plot(r.t, r.x[:, 0], color=col, linestyle=ls, label=lab)
        a2.plot(r.t, r.x[:, 1], color=col, linestyle=ls, label=_CASE_LABELS[c])
        data[c] = {"t": r.t, "theta": r.x[:, 0], "omega": r.x[:, 1], "u": r.u}
    data["final_theta"] = {c: float(runs[c].x[-1, 0]) for c in CLOSED_LOOP_CASES}
    x0 = d.cfg.simulation.x0
    _style_axes(a1, "time t [s]", "position θ [rad]",
                f"Closed-loop responses of {d.cfg.name} from θ0 = {x0[0]:g} rad")
    _style_axes(a2, "time t [s]", "velocity ω [rad/s]")
    a1.legend(loc="lower right", fontsize="small")
    a2.legend(loc="upper right", fontsize="small")
    ft = data["final_theta"]
    T = float(runs["nm-tp"].t[-1])
    caption = (f"Position and velocity of the three cases (sampled at "
               f"{d.cfg.control.sample_time:g} s). θ at {T:g} s: LM-LF {ft['lm-lf']:.3g}, "
               f"NM-LF {ft['nm-lf']:.3g}, NM-TP {ft['nm-tp']:.3g} rad.")
    return _finish(fig, "closed_loop", "Closed-loop responses (Fig. 8)", caption, data, out)


# -- Fig. 9 -----------------------------------------------------------------------------

@_default_style
def plot_weights_time(d: Designed, run: SimResult | None = None,
                      out: str | os.PathLike[str] | None = None) -> Plot:
    """Fig. 9: the weights w_r(ω(t)) along the NM-TP run.

    Parameters
    ----------
    run : SimResult, optional
        The ``nm-tp`` run (default: :func:`run_case`, sampled).

    Returns
    -------
    Plot
        ``data``: ``t``, ``omega``, ``weights`` (samples, vertices).
    """
    if run is None:
        run = run_case(d.cfg, d.model, d.ctrl, "nm-tp", sampled=True)
    t, w = run.t, run.x[:, 1]
    W = d.model.weights_batch(w[:, None])[0]
    fig, axes = _new_figure("weights_time")
    ax = axes[0, 0]
    for r in range(W.shape[1]):
        ax.plot(t, W[:, r], color=f"C{r}", label=f"w{r + 1}(ω(t))")
    _style_axes(ax, "time t [s]", "weight w_r [–]",
                f"Weights along the NM-TP run of {d.cfg.name}")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(loc="center right", fontsize="small")
    caption = (f"The weighting functions evaluated along the NM-TP run "
               f"({t.size} samples of {d.cfg.control.sample_time:g} s); at {t[-1]:g} s "
               + ", ".join(f"w{r + 1} = {W[-1, r]:.3g}" for r in range(W.shape[1])) + ".")
    return _finish(fig, "weights_time", "Weights over time (Fig. 9)", caption,
                   {"t": t, "omega": w, "weights": W}, out)


# -- fixed point ------------------------------------------------------------------------

@_default_style
def plot_fixed_point_error(module: Module, sil: SilResult | None = None,
                           out: str | os.PathLike[str] | None = None) -> Plot:
    """The fixed-point controller's error |u_C − u_float| against time along a SIL run
    (NM-TP), with the proven bound ``du_bound`` of the module's plan.

    u_C is the C controller's output word times its LSB; u_float the float TP law
    (:func:`tpgen.verify.sil.float_control_batch`) at the same states of the C loop
    (the module's recorded design, :meth:`Module.designed`).

    Parameters
    ----------
    module : Module
        An emitted dsp module without integral action.
    sil : SilResult, optional
        Its ``nm-tp`` run (default: :func:`tpgen.verify.sil.run_sil`,
        :data:`SIL_DURATION`).

    Returns
    -------
    Plot
        ``data``: ``t`` (the samples where u was computed), ``du`` [V], ``du_bound``,
        ``lsb`` [V], ``max_du``.

    Raises
    ------
    InputError
        The module has integral action (its float law needs the integrator of every
        sample, which a SIL result does not keep).
    """
    if module.integral:
        raise InputError("--module", f"{module.dir}: the fixed-point error figure is drawn "
                         "for regulation modules only (this one has integral action)")
    if sil is None:
        sil = run_sil(module.dir, case="nm-tp", duration=SIL_DURATION)
    d = module.designed()
    lsb = 2.0 ** -module.output.frac_bits
    n = len(sil.u_words)
    du = np.abs(np.asarray(sil.u_words, dtype=float) * lsb
                - float_control_batch(d.model, d.ctrl, sil.x[:n]))
    t = sil.t[:n]
    bound = float(module.plan.du_bound)
    fig, axes = _new_figure("fixed_point_error")
    ax = axes[0, 0]
    pos = du > 0
    zeros = int(np.sum(~pos))
    ax.plot(t[pos], du[pos], color="C0", linestyle="none", marker=".", markersize=1.5,
            label=f"|u_C − u_float| per sample (max {float(np.max(du, initial=0.0)):.3g} V)"
                  + (f"; {zeros} samples exactly 0 are not drawn" if zeros else ""))
    ax.axhline(bound, color="C3", linestyle="--", label=f"proven bound du_bound = {bound:.3g} V")
    ax.axhline(lsb, color="0.4", linestyle=":", label=f"1 LSB of u = {lsb:.3g} V")
    ax.set_yscale("log")
    _style_axes(ax, "time t [s]", "|u_C − u_float| [V]",
                f"Fixed-point error of {module.name} along SIL {sil.case} "
                f"({sil.steps} steps)")
    fig.legend(loc="outside lower center", fontsize="small", ncols=2)
    worst = float(np.max(du, initial=0.0))
    verdict = ("never above" if worst <= bound else "ABOVE")
    caption = (f"The C controller's output against the float TP law at the same states, "
               f"along the SIL run ({sil.case}, {t[-1] + module.sample_time_s:g} s, "
               f"{sil.plant} plant): max {worst:.3g} V = {worst / lsb:.3g} LSB, {verdict} "
               f"the proven bound {bound:.3g} V.")
    return _finish(fig, "fixed_point_error", "Fixed-point error along SIL", caption,
                   {"t": t, "du": du, "du_bound": bound, "lsb": lsb,
                    "max_du": worst}, out)


# -- all --------------------------------------------------------------------------------

def plot_all(d: Designed, out_dir: str | os.PathLike[str] | None = None, *,
             module: Module | None = None, sil: SilResult | None = None) -> list[Plot]:
    """Every figure, in the paper's order (the fixed-point figure last, with a module),
    written into ``out_dir`` as :data:`FILES` when given. The closed-loop runs are
    computed once and shared by Fig. 8 and 9."""
    require_matplotlib()
    folder = None if out_dir is None else Path(out_dir)

    def dest(name):
        return None if folder is None else folder / FILES[name]
    runs = closed_loop_runs(d)
    plots = [plot_friction_models(d.cfg, dest("friction_models")),
             plot_stribeck(d.cfg, dest("stribeck")),
             plot_weights_velocity(d, dest("weights_velocity")),
             plot_open_loop(d, out=dest("open_loop")),
             plot_closed_loop(d, runs, dest("closed_loop")),
             plot_weights_time(d, runs["nm-tp"], dest("weights_time"))]
    if module is not None and not module.integral and not module.has_observer:
        plots.append(plot_fixed_point_error(module, sil, dest("fixed_point_error")))
    return plots
