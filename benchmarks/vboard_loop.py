"""The drive image in closed loop on the virtual board (``tpgen vboard``): its speed, its
footprint and its worst tick (not a test; nothing is asserted). Prints one markdown
table.

Usage: python benchmarks/vboard_loop.py [--seconds 2.0]

Two modules, each with a TP observer and a [drive] table of 20 kHz PWM and 500 ns of
dead time (compensated), built with ``hal="drive"`` for the ``stm32f4`` board and run by
:func:`tpgen.target.vboard.drive_loop.run_drive` after a speed kick:

* the preset's LMI design (``examples/dc_servo_lmi.toml``, T_s = 50 µs: a tick per PWM
  period), kick 2 rad/s;
* the walk-through motor (``examples/my_motor_tuned.toml``, T_s = 100 µs: a tick per
  two PWM periods), kick 20 rad/s.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tpgen import cli                                              # noqa: E402
from tpgen.target.vboard.drive_loop import run_drive               # noqa: E402

CASES = (
    ("preset LMI design", "dc_servo_lmi.toml",
     "observer_decay_rate = 1000.0\nencoder_cpr = 2000\nadc_bits = 12\n", 2.0),
    ("walk-through motor", "my_motor_tuned.toml",
     "observer_decay_rate = 1000.0\nencoder_cpr = 2000\nadc_bits = 12\n"
     "current_full_scale = 20.0\n", 20.0),
)
DRIVE = "pwm_hz = 20000\ndeadtime_ns = 500\n"


def _module(tmp: Path, example: str, sensors: str) -> Path:
    cfg = tmp / example
    cfg.write_text((ROOT / "examples" / example).read_text()
                   + f"\n[sensors]\n{sensors}\n[drive]\n{DRIVE}")
    out = tmp / cfg.stem
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert cli.main(["emit", str(cfg), "--target", "dsp", "-o", str(out)]) == 0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="plant time after the kick")
    args = ap.parse_args()
    print("| module | verdict | plant s | wall s | plant s / wall s | ticks | worst tick "
          "[instructions] | ADC interrupt [instructions] | worst tick + ADC [cycles, worst "
          "case] | period [cycles] | flash [B] | RAM [B] |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        for name, example, sensors, kick in CASES:
            d = _module(Path(tmp), example, sensors)
            r = run_drive(d, duration=args.seconds, kick=kick, build_dir=Path(tmp) / f"{d.name}_fw")
            print(f"| {name} | {r.verdict}{'' if r.passed else ' (FAIL)'} | "
                  f"{r.plant_seconds:.3g} | {r.wall_s:.3g} | {r.speed:.3g} | {r.ticks} | "
                  f"{r.worst_tick_instructions} | {r.worst_adc_instructions} | "
                  f"{r.worst_tick_cycles} | {r.period_cycles:g} | "
                  f"{r.image.flash_bytes} | {r.image.ram_bytes} |", flush=True)


if __name__ == "__main__":
    main()
