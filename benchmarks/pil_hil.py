"""Benchmarks of the PIL/HIL link: prints figures (not a test; nothing is asserted).

Usage: python benchmarks/pil_hil.py [--rounds N] [--duration S] [BOARD ...]

For each board (default: every board with a qemu machine):

* PIL, closed loop: ``run_pil`` of the preset's NM-TP case (lock-step: the plant needs
  u_k before it can send x_{k+1}), steps per second over ``--duration`` seconds of
  plant time, the best and the median of ``--rounds`` runs;
* PIL, open loop: the same image under ``PilSession.run`` with 1, 4, 8 and the most
  frames in flight (``max_window``): what pipelining gives when the states are known
  in advance;
* HIL: ``run_hil`` over qemu started with its UART on a pty (``-chardev pty,mux=on``),
  which pyserial opens as it opens a USB serial adapter, at 921600 baud (a pty does
  not pace bytes at the baud rate: the UART's own limit is printed beside it): round
  trip median / 99th percentile / max, steps per second, the rate the link sustains,
  and the target's cycles per step when it has a cycle counter (qemu has none).

The machine's load average is printed with every figure: on a shared 2-core machine
qemu's two threads and the host compete for the cores, and the figures move with it.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import random
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tpgen.model.config import load_config  # noqa: E402
from tpgen.pipeline import design_servo, emit_servo  # noqa: E402
from tpgen.target.boards import board_names, load_board  # noqa: E402
from tpgen.target.firmware import build_firmware  # noqa: E402
from tpgen.target.pil_loop import run_hil, run_pil  # noqa: E402
from tpgen.target.codec import max_window  # noqa: E402
from tpgen.target.session import PilSession  # noqa: E402


def _load() -> str:
    return f"load {os.getloadavg()[0]:.1f}"


@contextlib.contextmanager
def _qemu_on_a_pty(elf: Path, machine: str):
    p = subprocess.Popen(["qemu-system-arm", "-M", machine, "-nographic", "-monitor", "none",
                          "-chardev", "pty,id=pil,mux=on", "-echr", "256",
                          "-serial", "chardev:pil", "-kernel", str(elf)],
                         stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, start_new_session=True)
    try:
        line = p.stdout.readline().decode()
        m = re.search(r"(/dev/pts/\d+)", line)
        if not m:
            raise RuntimeError(f"qemu did not say where its pty is: {line!r}")
        yield m[1]
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()


def _us(s: float) -> str:
    return f"{s * 1e6:.0f} us"


def bench_board(mod: Path, board: str, rounds: int, duration: float, work: Path) -> None:
    b = load_board(board)
    print(f"\n== {board} (qemu {b.qemu_machine}) ==")
    rates = []
    for _ in range(rounds):
        r = run_pil(mod, duration=duration, board=b, build_dir=work / f"pil-{board}")
        rates.append(r["steps_per_second"])
        assert r["mismatches"] == 0
    print(f"PIL closed loop, NM-TP {duration:g} s ({r['steps']} steps, lock-step): best "
          f"{max(rates):.0f}, median {statistics.median(rates):.0f} steps/s over {rounds} "
          f"runs; round trip median {_us(r['latency_s']['median'])}, 99 % "
          f"{_us(r['latency_s']['p99'])}; {_load()}")

    img = build_firmware(mod, work / f"pil-{board}", board=board)
    rng = random.Random(1)
    xs = [[rng.randint(-2 ** 20, 2 ** 20) for _ in range(3)] for _ in range(6000)]
    line = []
    with PilSession(img) as s:
        for w in (1, 4, 8, max_window(3)):
            best = 0.0
            for _ in range(rounds):
                t0 = time.perf_counter()
                s.run(xs, window=w)
                best = max(best, len(xs) / (time.perf_counter() - t0))
            line.append(f"window {w}: {best:.0f}")
    print(f"PIL open loop (PilSession.run, 6000 steps, best of {rounds}): "
          + ", ".join(line) + f" steps/s; {_load()}")

    hil_img = build_firmware(mod, work / f"hil-{board}", board=board, semihosting=False)
    with _qemu_on_a_pty(hil_img.elf, b.qemu_machine) as dev:
        runs = []
        for _ in range(rounds):
            runs.append(run_hil(mod, port=dev, baud=921600, board=b, duration=duration))
            assert runs[-1]["mismatches"] == 0
    best = max(runs, key=lambda v: v["steps_per_second"])
    lat = best["latency_s"]
    cyc = best["target_cycles"]
    print(f"HIL over qemu's pty at 921600 baud, NM-TP {duration:g} s: best "
          f"{best['steps_per_second']:.0f}, median "
          f"{statistics.median(v['steps_per_second'] for v in runs):.0f} steps/s; round trip "
          f"median {_us(lat['median'])}, 99 % {_us(lat['p99'])}, max {_us(lat['max'])}; "
          f"retries {sum(v['retries'] for v in runs)}; the link sustains "
          f"{best['link_rate_hz']:.0f} Hz (wire limit at 921600 baud: "
          f"{best['wire_rate_hz']:.0f} Hz) against the controller's "
          f"{best['controller_rate_hz']:.0f} Hz; target cycles per step: "
          + (f"{cyc['min']}/{cyc['mean']:.1f}/{cyc['max']}" if cyc else "no cycle counter")
          + f"; {_load()}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("boards", nargs="*", default=[n for n in board_names()
                                                  if load_board(n).qemu_machine])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=0.5)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="tpgen-bench-pil-") as tmp:
        work = Path(tmp)
        os.environ.setdefault("TPGEN_CACHE_DIR", str(work / "cache"))
        mod = work / "dc_servo"
        emit_servo(design_servo(load_config("dc-servo")), "dsp", mod)
        print(f"module: the dc-servo preset (Ts = 50 us: 20 kHz); {os.cpu_count()} cores; "
              f"{_load()}")
        for board in a.boards:
            bench_board(mod, board, a.rounds, a.duration, work)
    return 0


if __name__ == "__main__":
    sys.exit(main())
