"""Emit stage: the description of an emitted module — the one reader of ``manifest.json``.

``tpgen emit`` writes ``DIR/manifest.json`` beside the generated files; everything that
later reads a module (the cffi build, SIL, the firmware build, the target cost, PIL, the
report, the CLI) goes through :meth:`Module.from_dir`, which parses and validates it
once and returns typed signal formats and typed properties for every other field
(:attr:`Module.model_sha256`, :attr:`Module.integrator`, :attr:`Module.certificate`,
:meth:`Module.annotation`, ...); no other module reads the JSON. A bad, incomplete or
stale module (a file edited since tpgen wrote it, a manifest of another
:data:`MANIFEST_FORMAT`) is one :class:`ModuleError`, which the CLI reports as one line.

A hand-written controller that follows the generated API can be built into firmware
with a manifest of four keys: ``name``, ``sample_time_s``, ``inputs`` and ``output``
(signals with ``name``, ``frac_bits``, ``min``, ``max``; optional ``unit``,
``word_bits``). Generated modules also carry ``format``, ``target``, ``files`` (name →
SHA-256), ``plan``, ``model`` (the resolved config), ``tp_model`` and ``controller``
(the design: :meth:`Module.designed`) and the rest of what emit wrote; a module with a
TP observer also ``observer`` (its :class:`~tpgen.codegen.observer_plan.ObserverPlan`,
with its own format number: :attr:`Module.observer`), ``dx_bound`` and ``sensors``. A
manifest without ``observer`` is a full-state module, read as before.

Format versions
---------------
Every manifest tpgen writes carries ``format`` = :data:`MANIFEST_FORMAT` (stamped by
:func:`seal`), and its plan its own :data:`tpgen.codegen.plan.PLAN_FORMAT`. Each number
changes whenever its format changes (a field added, removed or given another meaning):
1 was tpgen 0.1.0, 2 tpgen 0.2.0 (integral action's error format, the plant check),
3 tpgen 0.3.0 (the number itself recorded). A manifest of another number — or a tpgen manifest
without one — is refused on read (:class:`ModuleFormatError`, a
:class:`tpgen.errors.FormatVersionError`: the file, both numbers, "emit the module
again"); the build cache emits such a module again by itself. A hand-written manifest
(no ``generator``) needs no number.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import jinja2
import numpy as np

from .. import __version__
from ..model.config import config_from_dict
from ..control.design import Designed, TPController
from ..control.observer import ObserverGains, error_matrices, observer_vertices
from ..errors import FormatVersionError, InputError
from ..tp.transform import TPModel
from .observer_plan import ObserverPlan
from .observer_render import render_with_observer
from .plan import FixedPointPlan, Format, PlanFormatError
from .render import render_plan
from ..util import folder_lock, interrupted, recover_folder, write_output

__all__ = ["Signal", "Module", "ModuleError", "ModuleFormatError", "TARGETS", "seal",
           "seal_ok", "SEAL_KEY", "MANIFEST_FORMAT", "read_manifest", "refuse_observer"]

TARGETS = ("dsp", "host", "plant")
_C_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_SIGNAL_KEYS = ("name", "frac_bits", "min", "max")
SEAL_KEY = "manifest_sha256"
#: The manifest's format number (see the module docstring): bump it whenever a field of
#: the manifest or its meaning changes.
MANIFEST_FORMAT = 3
_MAX_MANIFEST_BYTES = 1 << 24      # a manifest read without validation (read_manifest)


def _digest(manifest: dict) -> str:
    body = {k: v for k, v in manifest.items() if k != SEAL_KEY}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":"))
                          .encode()).hexdigest()


def seal(manifest: dict) -> dict:
    """The manifest as tpgen writes it: stamped ``format`` = :data:`MANIFEST_FORMAT` and
    sealed with ``manifest_sha256``, the SHA-256 of its canonical JSON without that key.
    tpgen seals every manifest it writes; a hand edit breaks the seal."""
    stamped = dict(manifest, format=MANIFEST_FORMAT)
    return dict(stamped, **{SEAL_KEY: _digest(stamped)})


def seal_ok(manifest: dict) -> bool | None:
    """True if the seal matches, False if it does not (edited), None if unsealed (a
    hand-written manifest, or one from a tpgen without seals)."""
    got = manifest.get(SEAL_KEY)
    if got is None:
        return None
    return got == _digest(manifest)


class ModuleError(InputError):
    """An emitted module is missing, malformed, incomplete or edited since emit."""


class ModuleFormatError(ModuleError, FormatVersionError):
    """A manifest (or its plan) of another format number than this tpgen's: the key is
    the file, the message names both numbers and says to emit the module again."""


def read_manifest(folder: str | os.PathLike[str]) -> dict | None:
    """The JSON object in ``folder/manifest.json`` as it is, unvalidated, of any format
    (None when there is none, it is larger than 16 MiB, unreadable or not an object):
    for a look at a folder (is it a dsp module? tpgen's own?), never to use a module —
    that is :meth:`Module.from_dir`."""
    try:
        with open(Path(folder) / "manifest.json", "rb") as f:
            data = json.loads(f.read(_MAX_MANIFEST_BYTES))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _check_format(data: dict, mpath: Path) -> None:
    """Refuse a tpgen manifest of another :data:`MANIFEST_FORMAT` (a hand-written one,
    without ``generator``, needs no number)."""
    fmt = data.get("format")
    if fmt == MANIFEST_FORMAT or (fmt is None and "generator" not in data):
        return
    by = (f"{data.get('generator')} {data.get('generator_version', '')}".strip()
          if isinstance(data.get("generator"), str) else None)
    raise ModuleFormatError(str(mpath), "manifest", fmt, MANIFEST_FORMAT,
                            "emit the module again", generator=by)


@dataclass(frozen=True)
class Signal(Format):
    """One signal of a module: a state input x[j] or the output u (a :class:`Format`);
    ``declared_min``/``declared_max`` the range the config declared (generated modules;
    None in a hand-written manifest).
    """

    declared_min: float | None = None
    declared_max: float | None = None

    def q_range(self) -> tuple[int, int]:
        """The integer range: ``(ceil(min·2^f), floor(max·2^f))`` clipped to int32."""
        f = self.frac_bits
        lo = max(-(2 ** 31), min(2 ** 31 - 1, math.ceil(self.min * 2.0 ** f)))
        hi = max(-(2 ** 31), min(2 ** 31 - 1, math.floor(self.max * 2.0 ** f)))
        return lo, hi

    def to_dict(self) -> dict:
        return {"name": self.name, "unit": self.unit, "frac_bits": self.frac_bits,
                "word_bits": self.word_bits, "min": self.min, "max": self.max}


@dataclass(frozen=True)
class Module:
    """A validated emitted (or hand-written) module.

    Attributes
    ----------
    dir : Path
        The module's folder (resolved).
    name : str
        C prefix of every symbol.
    target : str or None
        "dsp", "host" or "plant"; None for a hand-written controller.
    sample_time_s : float
    inputs : tuple of Signal
        The state inputs (empty for a plant).
    output : Signal or None
        The command u (None for a plant).
    files : dict
        Generated file name → SHA-256 ({} for a hand-written module).
    raw : dict
        The manifest as read: private to this module (read the typed properties).
    """

    dir: Path
    name: str
    target: str | None
    sample_time_s: float
    inputs: tuple
    output: Signal | None
    files: dict
    raw: dict

    @classmethod
    def from_dir(cls, path: str | os.PathLike[str], *,
                 target: str | tuple | None = None) -> Module:
        """Read and validate ``path/manifest.json`` and the module's files.

        Parameters
        ----------
        path : path-like
            The module's folder.
        target : str or tuple of str, optional
            The target(s) the caller needs; any other is an error.

        Raises
        ------
        ModuleError
            No or invalid manifest; a name that is not a C identifier; the wrong target;
            missing or malformed signals; a non-positive sample time; a missing file; a
            file whose SHA-256 differs from the manifest's (edited since emit); a header
            whose ``<NAME>_NX`` disagrees with the inputs; a ``.c`` or ``.h`` that is
            not what the manifest's ``plan`` renders (:func:`_check_rendered`: edited
            and resealed, or written by a tpgen that renders it otherwise).
        """
        d = Path(path).resolve()
        mpath = d / "manifest.json"
        if not mpath.is_file():
            raise ModuleError(str(path), "not an emitted module (no manifest.json); run "
                              "`tpgen emit --target dsp` first")
        if interrupted(d):
            _recover(d, path)
        with folder_lock(d, shared=True, key=str(path)):   # no emit switches it meanwhile
            try:
                data = json.loads(mpath.read_text())
            except (OSError, UnicodeDecodeError, ValueError) as exc:
                raise ModuleError(str(mpath), f"not a readable JSON manifest: {exc}") from None
            mod = _parse(d, path, data, target)
            _check_files(mod)
            if "plan" in data:            # parsed and validated once, here
                plan = mod.plan
                if plan.name != mod.name or plan.n_measured != mod.nx:
                    raise ModuleError(str(mpath), f"'plan' is for {plan.name!r} with "
                                      f"{plan.n_measured} inputs, the manifest for "
                                      f"{mod.name!r} with {mod.nx}")
            if "observer" in data:
                _check_observer(mod)
            _check_rendered(mod)
        return mod

    def annotate(self, key: str, value: object) -> Module:
        """Record ``key: value`` in the manifest (e.g. the measured target cost),
        resealed, written atomically under the folder's lock; the module re-read."""
        with folder_lock(self.dir, key=str(self.dir)):
            data = json.loads((self.dir / "manifest.json").read_text())
            if data != self.raw:
                raise ModuleError(str(self.dir / "manifest.json"), "changed while in use "
                                  "(another tpgen run emitted it again)")
            data[key] = value
            write_output(self.dir / "manifest.json",
                         (json.dumps(seal(data) if SEAL_KEY in data else data, indent=2,
                                     sort_keys=True) + "\n").encode(),
                         key=str(self.dir))
        return Module.from_dir(self.dir, target=self.target)

    # -- derived ------------------------------------------------------------------------

    @property
    def nx(self) -> int:
        return len(self.inputs)

    @property
    def c_file(self) -> Path:
        return self.dir / (f"{self.name}_plant.c" if self.target == "plant" else
                           f"{self.name}.c")

    @property
    def h_file(self) -> Path:
        return self.dir / (f"{self.name}_plant.h" if self.target == "plant" else
                           f"{self.name}.h")

    @property
    def sample_period_ns(self) -> int:
        """The sample time rounded to whole nanoseconds."""
        return int(round(self.sample_time_s * 1e9))

    @cached_property
    def plan(self) -> FixedPointPlan:
        """The fixed-point plan the module was rendered from (generated dsp/host)."""
        where = str(self.dir / "manifest.json")
        try:
            return FixedPointPlan.from_dict(self._required("plan"), where=where)
        except FormatVersionError as exc:
            raise ModuleFormatError(where, "plan", exc.found, exc.expected,
                                    "emit the module again") from None
        except PlanFormatError as exc:
            raise ModuleError(str(self.dir / "manifest.json"),
                              f"'plan' is malformed ({exc}): emitted by another version "
                              f"of tpgen? emit it again") from None

    @cached_property
    def observer(self) -> ObserverPlan | None:
        """The plan of the module's TP observer ``<name>_observe`` (None: full state)."""
        return _observer_plan(self) if self.has_observer else None

    @property
    def has_observer(self) -> bool:
        """Whether the module estimates a state (``<name>_observe``)."""
        return "observer" in self.raw

    @property
    def dx_bound(self) -> tuple[float, ...] | None:
        """The proved |x̂_C − x̂_float| per state (None: none recorded)."""
        return None if self.raw.get("dx_bound") is None else tuple(self.raw["dx_bound"])

    @property
    def model(self) -> dict:
        """The resolved config the module was generated from."""
        return self._required("model")

    # -- what emit (and later commands) recorded -----------------------------------------

    @property
    def format(self) -> int | None:
        """The manifest's format number (:data:`MANIFEST_FORMAT`; None: hand-written)."""
        return self.raw.get("format")

    @property
    def generator(self) -> str | None:
        """Who wrote the module, ``"tpgen 0.2.0"`` (None: hand-written)."""
        g = self.raw.get("generator")
        if not isinstance(g, str):
            return None
        return f"{g} {self.raw.get('generator_version', '')}".strip()

    @property
    def model_sha256(self) -> str | None:
        """SHA-256 of the resolved config the module was generated from
        (:meth:`tpgen.model.config.Config.sha256`; None: hand-written)."""
        return self.raw.get("model_sha256")

    @property
    def manifest_sha256(self) -> str | None:
        """The manifest's seal (None: unsealed, hand-written)."""
        return self.raw.get(SEAL_KEY)

    @property
    def has_plan(self) -> bool:
        """Whether the manifest records the fixed-point plan (generated dsp/host)."""
        return "plan" in self.raw

    @cached_property
    def integrator(self) -> Signal | None:
        """Integral action's z (its format; None: a regulation module)."""
        z = self.raw.get("integrator")
        return None if z is None else _signal(z, self.dir / "manifest.json")

    @property
    def integral(self) -> bool:
        """Whether the module has integral action (``step(st, x, r)``)."""
        return self.integrator is not None

    @cached_property
    def references(self) -> tuple[Signal, ...]:
        """The reference inputs r[] of integral action (their formats; () without).

        Raises
        ------
        ModuleError
            ``references`` is not a non-empty list of signals, or is there without the
            ``integrator`` (or the integrator without it): a step takes a reference
            exactly when it integrates the tracking error.
        """
        mpath = self.dir / "manifest.json"
        refs = self.raw.get("references")
        if refs is None:
            if "integrator" in self.raw:
                raise ModuleError(str(mpath), "'integrator' without 'references': the step "
                                  "of a module with integral action takes the reference")
            return ()
        if not isinstance(refs, list) or not refs:
            raise ModuleError(str(mpath), f"'references' must be a non-empty list, got "
                              f"{refs!r}")
        if "integrator" not in self.raw:
            raise ModuleError(str(mpath), "'references' without 'integrator': only a module "
                              "with integral action takes a reference")
        return tuple(_signal(r, mpath) for r in refs)

    @property
    def du_bound(self) -> float | None:
        """The proven bound on |u_C − u_float| [V] (None: not recorded)."""
        v = self.raw.get("du_bound")
        return None if v is None else float(v)

    @property
    def lut(self) -> dict:
        """The weight table's summary as emit recorded it (points, bytes,
        max_weight_error, ...; {} when not recorded)."""
        return dict(self.raw.get("lut") or {})

    @property
    def certificate(self) -> dict | None:
        """The stability certificate emit recorded (None: none)."""
        return self.raw.get("certificate")

    @property
    def plant_check(self) -> dict | None:
        """The plant check emit recorded (None: none)."""
        return self.raw.get("plant_check")

    @property
    def warnings(self) -> tuple[str, ...]:
        """The design warnings emit recorded."""
        return tuple(self.raw.get("warnings") or ())

    @property
    def misra(self) -> dict | None:
        """The MISRA record of the generated C (None: none)."""
        return self.raw.get("misra")

    @property
    def params(self) -> dict:
        """A plant module's parameters (name → value of ``<name>_plant_params_t``)."""
        return dict(self._required("params"))

    @property
    def substeps(self) -> int | None:
        """A plant module's RK4 substeps per sample (None: not a plant)."""
        return self.raw.get("substeps")

    def annotation(self, key: str) -> object | None:
        """What :meth:`annotate` recorded under ``key`` (``cortex_m4``, ``pil``, ``hil``,
        ...), None when nothing was."""
        return self.raw.get(key)

    def to_dict(self) -> dict:
        """The manifest as JSON (a copy), for a renderer that takes the whole context
        (:func:`tpgen.codegen.emit.render_harness`)."""
        return json.loads(json.dumps(self.raw))

    def designed(self) -> Designed:
        """The design the module was generated from, as emit recorded it (config, TP
        model, vertex gains, the observer's gains ``observer_gains``): verification
        reads it instead of designing again."""
        try:
            cfg, model = config_from_dict(self.model), TPModel.from_dict(
                self._required("tp_model"))
            obs = _observer_gains(self.raw.get("observer_gains"), model, cfg)
            return Designed(cfg=cfg, model=model, observer=obs,
                            ctrl=TPController.from_dict(self._required("controller")))
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ModuleError):
                raise
            raise ModuleError(str(self.dir / "manifest.json"), f"the recorded design is "
                              f"malformed ({type(exc).__name__}: {exc})") from None

    def declared_ranges(self) -> dict:
        """State name → [declared_min, declared_max] of the module's inputs."""
        sig = list(self.inputs) + ([self.integrator] if self.integrator else [])
        return {s.name: [s.declared_min, s.declared_max] for s in sig
                if s.declared_min is not None and s.declared_max is not None}

    def q_range(self, j: int) -> tuple[int, int]:
        """The integer range of x[j]."""
        return self.inputs[j].q_range()

    def _required(self, key: str):
        if key not in self.raw:
            raise ModuleError(str(self.dir / "manifest.json"), f"'{key}' missing: not a "
                              "module generated by tpgen emit")
        return self.raw[key]

def _parse(d: Path, path: str | os.PathLike[str], data: object,
           target: str | tuple | None) -> Module:
    """The module the manifest ``data`` describes, validated (not its files)."""
    mpath = d / "manifest.json"
    if not isinstance(data, dict):
        raise ModuleError(str(mpath), "must be a JSON object")
    if seal_ok(data) is False:
        raise ModuleError(str(mpath), "edited since tpgen wrote it (its "
                          f"{SEAL_KEY} does not match): emit the module again")
    _check_format(data, mpath)
    name = data.get("name")
    if not isinstance(name, str) or not _C_IDENT.match(name):
        raise ModuleError(str(mpath), f"'name' must be a C identifier, got {name!r}")
    tgt = data.get("target")
    if tgt is not None and tgt not in TARGETS:
        raise ModuleError(str(mpath), f"unknown target {tgt!r}")
    wanted = (target,) if isinstance(target, str) else target
    if wanted is not None and (tgt or "dsp") not in wanted:
        raise ModuleError(str(path), f"module target is {tgt!r}, need "
                          f"{' or '.join(repr(w) for w in wanted)}")
    ts = data.get("sample_time_s")
    if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not ts > 0:
        raise ModuleError(str(mpath), f"'sample_time_s' must be > 0, got {ts!r}")
    inputs: tuple = ()
    output = None
    if tgt != "plant":
        raw_in = data.get("inputs")
        if not isinstance(raw_in, list) or not raw_in:
            raise ModuleError(str(mpath), "'inputs' must be a non-empty list")
        inputs = tuple(_signal(s, mpath) for s in raw_in)
        if not isinstance(data.get("output"), dict):
            raise ModuleError(str(mpath), "'output' missing")
        output = _signal(data["output"], mpath)
    files = data.get("files") or {}
    if not isinstance(files, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
        raise ModuleError(str(mpath), "'files' must map file names to SHA-256")
    if any(Path(k).name != k or k.startswith(".") for k in files):
        raise ModuleError(str(mpath), "'files' may name only files of the module's "
                          "own folder")
    return Module(dir=d, name=name, target=tgt, sample_time_s=float(ts), inputs=inputs,
                  output=output, files=dict(files), raw=data)


def _check_files(m: Module) -> None:
    """Every file of the module exists and has the SHA-256 the manifest lists; the
    header's ``<NAME>_NX`` agrees with the inputs."""
    for p in (m.c_file, m.h_file):
        if not p.is_file():
            raise ModuleError(str(p), "missing: the module is incomplete")
    for fname, sha in sorted(m.files.items()):
        p = m.dir / fname
        try:
            got = hashlib.sha256(p.read_bytes()).hexdigest()
        except OSError:
            raise ModuleError(str(p), "missing: the module is incomplete") from None
        if got != sha:
            raise ModuleError(str(p), "edited since tpgen wrote it (its SHA-256 "
                              "differs from the manifest's): emit the module again")
    if m.target != "plant":
        up = m.name.upper()
        nx = re.search(rf"#\s*define\s+{up}_NX\s+\(?\s*(\d+)", m.h_file.read_text())
        if nx and int(nx.group(1)) != m.nx:
            raise ModuleError(str(m.h_file), f"{up}_NX = {nx.group(1)} but the "
                              f"manifest lists {m.nx} inputs")


def _check_rendered(m: Module) -> None:
    """A generated controller's ``.c`` and ``.h`` are what its own plan renders.

    Emission is deterministic (:func:`tpgen.codegen.render.render_plan`), so the files
    of a dsp or host module that tpgen wrote are exactly the rendering of the manifest's
    ``plan`` for its ``target`` and ``model_sha256`` (with its ``observer`` plan when it
    has one: :func:`tpgen.codegen.observer_render.render_with_observer`). The file
    hashes and the seal are unkeyed SHA-256s that anyone can recompute after an edit;
    the rendering is not: a table word changed in the ``.c`` and resealed by hand is
    refused here. Every module
    that records a ``plan`` is checked, whoever its ``generator``; one without a plan
    (a hand-written controller, or a plant module: its own renderer) is not, and
    nothing then claims its C is a tpgen law: SIL, the sweeps, PIL and HIL need the
    plan and refuse it (``'plan' missing``), the firmware builds it as the user's C.

    Notes
    -----
    Costs one rendering with the templates the process compiled once: about 1.2 ms a
    load of the preset's module, plus about 40 ms to compile them on a process's first.
    """
    if m.target == "plant" or not m.has_plan:
        return
    try:
        rendered = (render_plan(m.plan, m.target or "dsp", m.model_sha256)
                    if m.observer is None else
                    render_with_observer(m.plan, m.observer, m.model_sha256))
    except (ArithmeticError, LookupError, TypeError, ValueError,
            jinja2.TemplateError) as exc:
        raise ModuleError(str(m.dir / "manifest.json"), f"its 'plan' cannot be rendered "
                          f"({exc}): emit it again") from None
    for name, text in sorted(rendered.items()):
        p = m.dir / name
        # the files were just hashed against the manifest (_check_files): compare the
        # rendering with those hashes instead of reading the files again
        if m.files.get(name) != hashlib.sha256(text).hexdigest():
            version = m.raw.get("generator_version")
            why = ("" if version in (None, __version__) else
                   f" (written by tpgen {version}, rendered by tpgen {__version__})")
            raise ModuleError(str(p), f"does not match its plan{why}: emit it again")


def refuse_observer(m: Module, what: str) -> None:
    """ModuleError naming the module when it has an observer, which ``what`` (PIL, HIL,
    the firmware) does not run yet: it would feed the controller the plant's exact
    state, not the sensor words through ``<name>_observe``."""
    if m.has_observer:
        op = m.observer
        est = ", ".join(n for n in op.states if n not in op.measured)
        raise ModuleError(str(m.dir), f"{m.name} estimates {est} with its TP observer "
                          f"({m.name}_observe), which {what} does not run yet: verify it "
                          "with `tpgen sil`")


def _observer_plan(m: Module) -> ObserverPlan:
    """The manifest's ``observer``, parsed (ModuleFormatError for another format,
    ModuleError when malformed)."""
    where = str(m.dir / "manifest.json")
    try:
        return ObserverPlan.from_dict(m.raw["observer"], where=where)
    except FormatVersionError as exc:
        raise ModuleFormatError(where, "observer plan", exc.found, exc.expected,
                                "emit the module again") from None
    except PlanFormatError as exc:
        raise ModuleError(where, f"'observer' is malformed ({exc}): emitted by another "
                          "version of tpgen? emit it again") from None


def _observer_gains(rec: dict | None, model: TPModel, cfg) -> ObserverGains | None:
    """The observer's gains as emit recorded them (``C``, ``L``, ``method``), with the
    vertices' (Φ_r, Γ_r) of the recorded TP model at the config's sample time (None:
    no observer)."""
    if rec is None:
        return None
    Ts = cfg.control.sample_time
    C, L = np.asarray(rec["C"], dtype=float), np.asarray(rec["L"], dtype=float)
    Phi, Gamma = observer_vertices(model, Ts)
    eig = np.stack([np.sort_complex(np.linalg.eigvals(E))
                    for E in error_matrices(Phi, L, C)])
    return ObserverGains(L=L, Phi=Phi, Gamma=Gamma, C=C, sample_time=float(Ts),
                         method=str(rec["method"]), eigenvalues=eig)


def _check_observer(m: Module) -> None:
    """An observer module's observer plan is of its controller: the same name and
    states, on the dsp target (the only one that emits ``<name>_observe``)."""
    mpath = m.dir / "manifest.json"
    op = m.observer
    if m.target not in (None, "dsp"):
        raise ModuleError(str(mpath), f"'observer' in a {m.target} module: only the dsp "
                          "target emits the observer")
    if not m.has_plan or op.name != m.name or op.nx != m.nx:
        raise ModuleError(str(mpath), f"'observer' is for {op.name!r} with {op.nx} states, "
                          f"the manifest for {m.name!r} with {m.nx} inputs")


def _signal(s, mpath) -> Signal:
    if not isinstance(s, dict):
        raise ModuleError(str(mpath), f"a signal must be an object, got {s!r}")
    missing = [k for k in _SIGNAL_KEYS if k not in s]
    if missing:
        raise ModuleError(str(mpath), f"signal {s.get('name')!r} lacks {missing}")
    try:
        return Signal(name=str(s["name"]), unit=str(s.get("unit", "")),
                      frac_bits=int(s["frac_bits"]), word_bits=int(s.get("word_bits", 32)),
                      min=float(s["min"]), max=float(s["max"]),
                      declared_min=(None if s.get("declared_min") is None
                                    else float(s["declared_min"])),
                      declared_max=(None if s.get("declared_max") is None
                                    else float(s["declared_max"])))
    except (TypeError, ValueError):
        raise ModuleError(str(mpath), f"signal {s.get('name')!r} has a non-numeric "
                          "format") from None


def _recover(d: Path, path: str | os.PathLike[str]) -> None:
    """Complete the switch an emit that was killed left (or refuse the module)."""
    try:
        with folder_lock(d, key=str(path), timeout=10.0):
            recover_folder(d, key=str(path))
    except InputError as exc:             # its message says what the folder holds
        raise ModuleError(str(path), "an emit into this folder was interrupted: "
                          f"{exc.message}") from None
