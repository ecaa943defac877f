"""Sweeps on every core and on a Dask cluster (tpgen.verify.sweep): the same report for
any number of workers, run i seeded by (seed, i) alone, a clean stop on Ctrl-C and
SIGTERM (the runs so far reported, no worker left), and the one-line errors."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
from collections import OrderedDict
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tpgen.errors import InputError
from tpgen.verify import sweep
from tpgen.cbuild import cache_dir
from tpgen.verify.sil import run_sweep, sweep_spec

ROOT = Path(__file__).resolve().parents[1]
RUNS, DURATION = 12, 0.2
# how a run went; the rest of the report must be equal field for field
HOW = {"wall_s", "backend", "workers"}
ARRAYS = ("factors", "final_theta", "run_dtheta", "run_du_v", "run_mismatches")


def assert_same_sweep(a, b, runs=None):
    """Every field of the two summaries but HOW, the per-run arrays and the failures."""
    sa, sb = a.summary(), b.summary()
    assert sa.keys() == sb.keys()
    assert {k: v for k, v in sa.items() if k not in HOW} == \
        {k: v for k, v in sb.items() if k not in HOW}
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.failures == b.failures


@pytest.fixture(scope="module")
def serial(dsp_dir):
    r = run_sweep(dsp_dir, RUNS, duration=DURATION, jobs=1)
    assert r.backend == "serial" and r.workers == 1 and r.runs == RUNS
    # 0.2 s is too short for the preset's -1 1/s pole to settle: every run inconclusive
    assert r.verdicts == {"inconclusive": RUNS} and r.mismatches == 0
    return r


@pytest.fixture(scope="module")
def failing(tmp_path_factory):
    """examples/small_servo.toml with Ts = 0.5 s (the sampled loop diverges), emitted
    through the library: every run fails, with its own reason."""
    from tpgen.model.config import config_from_dict
    from tpgen.pipeline import design_servo, emit_servo
    raw = tomllib.loads((ROOT / "examples" / "small_servo.toml").read_text())
    raw["control"]["sample_time"] = 0.5
    out = tmp_path_factory.mktemp("div") / "small_servo"
    emit_servo(design_servo(config_from_dict(raw)), "dsp", out)
    return out


def test_two_processes_report_what_one_does(dsp_dir, serial):
    r = run_sweep(dsp_dir, RUNS, duration=DURATION, jobs=2)
    assert r.backend == "processes" and r.workers == 2
    assert_same_sweep(serial, r)


def test_failures_and_the_first_failure_are_the_same_in_parallel(failing):
    a = run_sweep(failing, 6, duration=4.0, seed=7, jobs=1)
    b = run_sweep(failing, 6, duration=4.0, seed=7, jobs=2)
    assert a.converged == 0 and len(a.failures) == 6
    assert len({why for _, why in a.failures}) > 1          # each run its own numbers
    assert_same_sweep(a, b)
    assert b.summary()["first_failure"]["run"] == 0


def test_a_local_dask_cluster_reports_what_this_process_does(dsp_dir, serial):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        r = run_sweep(dsp_dir, RUNS, duration=DURATION, scheduler=cluster.scheduler_address)
    assert r.backend == "dask" and r.workers == 2
    assert_same_sweep(serial, r)


def test_run_i_depends_on_seed_and_i_only(dsp_dir, serial):
    longer = run_sweep(dsp_dir, 20, duration=DURATION, jobs=1)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(longer, name)[:RUNS], getattr(serial, name))
    children = np.random.SeedSequence(0).spawn(20)
    for i in (0, 5, 19):
        rng = np.random.default_rng(children[i])
        assert sweep.perturbation(0, i) == (rng.uniform(0.7, 1.3), rng.uniform(0.8, 1.2))
        assert tuple(longer.factors[i]) == sweep.perturbation(0, i)
    other = np.array([sweep.perturbation(1, i) for i in range(20)])
    assert not np.any(other == longer.factors)
    f = longer.factors
    assert np.all((0.7 <= f[:, 0]) & (f[:, 0] < 1.3) & (0.8 <= f[:, 1]) & (f[:, 1] < 1.2))


def test_a_worker_elsewhere_writes_the_modules_it_is_sent(dsp_dir, monkeypatch):
    """A cluster's worker that cannot see the folders writes the bundle into its own
    build cache and gets the same runs."""
    spec = sweep_spec(dsp_dir, duration=DURATION)
    here = sweep.run_chunk(spec, 3, 6)
    away = replace(spec, dirs=tuple(f"/nonexistent/{t}" for t in ("dsp", "host", "plant")),
                   bundle=sweep.bundle_of(spec.dirs))
    monkeypatch.setattr(sweep, "_LOADED", OrderedDict())      # a fresh worker
    there = sweep.run_chunk(away, 3, 6)
    for name in ("factors", "final_theta", "dtheta", "du_v", "mismatches"):
        np.testing.assert_array_equal(getattr(here, name), getattr(there, name))
    assert here.reasons == there.reasons
    written = sorted(p.name for p in (cache_dir() / "sweeps").iterdir())
    assert [n.split("-")[1] for n in written] == ["dsp", "host", "plant"]
    # a folder that changed since the sweep started is refused, in one line
    bad = replace(spec, manifests=("0" * 64,) + spec.manifests[1:])
    monkeypatch.setattr(sweep, "_LOADED", OrderedDict())
    with pytest.raises(InputError, match="changed since the sweep started"):
        sweep.run_chunk(bad, 0, 1)


# -- the command line ------------------------------------------------------------------

def _cli(*args, env=None, prelude=""):
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e.update(env or {})
    code = f"{prelude}\nimport sys\nfrom tpgen.cli import main\nsys.exit(main({list(map(str, args))!r}))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=e, timeout=120)


def _one_line(r, start):
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert r.stdout == "" and len(r.stderr.splitlines()) == 1, r.stderr
    assert r.stderr.startswith(start), r.stderr
    return r.stderr


@pytest.mark.parametrize("jobs", ["0", "-1", "two"])
def test_jobs_below_one_is_one_line(cli, dsp_dir, jobs):
    _one_line(cli("sil", dsp_dir, "--sweep", "2", "--jobs", jobs),
              "tpgen: error: arguments: argument --jobs: ")


def test_jobs_and_scheduler_only_with_a_sweep(cli, dsp_dir):
    _one_line(cli("sil", dsp_dir, "--jobs", "2"), "tpgen: error: --jobs: only with --sweep")
    _one_line(cli("sil", dsp_dir, "--sweep", "2", "--jobs", "2", "--scheduler",
                  "tcp://127.0.0.1:1"), "tpgen: error: --jobs: not used with --scheduler")


def test_scheduler_without_dask_is_one_line(dsp_dir):
    r = _cli("sil", dsp_dir, "--sweep", "2", "--scheduler", "tcp://127.0.0.1:1",
             prelude="import sys; sys.modules['distributed'] = None   # import fails")
    assert _one_line(r, "tpgen: error: ") == ("tpgen: error: --scheduler: dask.distributed "
                                              "not installed: pip install tpgen[dask]\n")


def test_an_unreachable_scheduler_is_one_line(cli, dsp_dir):
    pytest.importorskip("distributed")
    with socket.socket() as s:            # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    addr = f"tcp://127.0.0.1:{port}"
    r = _cli("sil", dsp_dir, "--sweep", "2", "--scheduler", addr,
             env={"DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "1s"})
    assert addr in _one_line(r, "tpgen: error: --scheduler: cannot reach the Dask scheduler")
    r = _cli("sil", dsp_dir, "--sweep", "2", "--scheduler", "nonsense://x")
    assert "'nonsense://x' is not a Dask scheduler address" in _one_line(r, "tpgen: error: ")


def _children(pid):
    """(pid, command line) of the processes whose parent is ``pid``."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            out.append((int(d), cmd))
    return out


def _gone(pids, within=10.0):
    end = time.monotonic() + within
    while time.monotonic() < end:
        left = [p for p in pids if Path(f"/proc/{p}").exists()
                and Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
        if not left:
            return []
        time.sleep(0.1)
    return left


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_an_interrupted_sweep_stops_its_workers_and_reports_the_runs_so_far(dsp_dir, how):
    """Ctrl-C reaches the whole process group at a terminal (the workers ignore it, the
    CLI stops them); SIGTERM reaches the CLI alone. Either way: exit 130 / 143, one line
    on stderr, the report of the runs finished so far on stdout, no process left."""
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    p = subprocess.Popen([sys.executable, "-m", "tpgen.cli", "sil", str(dsp_dir), "--sweep",
                          "20000", "--duration", str(DURATION), "--jobs", "2", "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=e,
                         start_new_session=True)
    try:
        end = time.monotonic() + 60
        while len([c for c in _children(p.pid) if "spawn_main" in c[1]]) < 2:
            assert p.poll() is None and time.monotonic() < end, p.communicate()
            time.sleep(0.05)
        time.sleep(4.0)                   # the workers import tpgen, then run chunks
        kids = [pid for pid, _ in _children(p.pid)]
        if how == "ctrl-c":
            os.killpg(p.pid, signal.SIGINT)
        else:
            p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert (p.returncode, err) == ((130, "tpgen: interrupted\n") if how == "ctrl-c" else
                                   (143, "tpgen: terminated by SIGTERM\n"))
    assert _gone(kids) == [], "processes left behind"
    s = json.loads(out)
    assert s["interrupted"] is True and s["pass"] is False and s["requested_runs"] == 20000
    assert s["backend"] == "processes" and s["workers"] == 2 and 0 <= s["runs"] < 20000
    if how == "ctrl-c" and s["runs"]:     # the runs reported are the sweep of that many
        full = run_sweep(dsp_dir, s["runs"], duration=DURATION, jobs=1).summary()
        assert full["verdicts"] == {"inconclusive": s["runs"]} and not s["all_converged"]
        same = HOW | {"requested_runs", "interrupted", "all_converged"}
        assert {k: v for k, v in s.items() if k not in same | {"pass"}} == \
            {k: v for k, v in full.items() if k not in same}
