"""The README's walk-through (issue 12, item 5) runs end to end on the example motor:
the commands are read from the README's block, so the README and this test cannot drift
apart. They run in a copy of examples/; the `hil` line talks to qemu's STM32F405 over a
pseudo-terminal in place of /dev/ttyACM0."""

from __future__ import annotations

import re
import shlex
import shutil

import pytest

from tests.conftest import ROOT, qemu_pids, run_cli
from tests.test_hil import qemu_on_a_pty


def _walkthrough_lines() -> list[list[str]]:
    text = (ROOT / "README.md").read_text()
    sec = text[text.index("## Walk-through: from your own motor to firmware"):]
    block = re.search(r"```sh\n(.*?)```", sec, re.S)[1]
    return [shlex.split(ln) for ln in block.splitlines() if ln and not ln.startswith("#")]


def walkthrough_commands() -> list[list[str]]:
    return [ln[1:] for ln in _walkthrough_lines() if ln[0] == "tpgen"]


def walkthrough_folders() -> list[str]:
    """The folders the block makes (``mkdir -p build``) before its commands."""
    return [a for ln in _walkthrough_lines() if ln[:2] == ["mkdir", "-p"] for a in ln[2:]]


def test_the_walkthrough_names_every_step():
    cmds = [c[0] for c in walkthrough_commands()]
    assert cmds == ["identify", "identify", "design", "plot", "emit", "sil", "sil",
                    "firmware", "pil", "flash", "hil", "report"]


#: what each step must print (or leave behind), by its index in the block
def _check(i: int, args: list[str], r, work) -> None:
    out, cmd = r.stdout, args[0]
    if i == 0:                                                  # identify friction
        friction = (work / args[args.index("-o") + 1]).read_text()
        assert friction.startswith("[friction]") or "\n[friction]" in friction
    elif cmd == "identify":
        assert "J" in out
    elif cmd == "design":
        assert r.stderr == "" and "stability: certified" in out   # no design warning
    elif cmd == "plot":
        assert len(list((work / "build" / "second_motor_plots").glob("*.png"))) >= 6
    elif cmd == "sil":
        assert ("converged: 20/20" if "--sweep" in args else "PASS") in out
    elif cmd == "firmware":
        assert "for stm32f4" in out
    elif cmd == "pil":
        assert "mismatches vs bit-exact model: 0" in out
    elif cmd == "flash":
        assert out.startswith("openocd ") and "verify" in out
    elif cmd == "hil":
        assert "PASS" in out
    elif cmd == "report":
        assert (work / "build" / "second_motor_report.html").stat().st_size > 100_000


class Walk:
    """The block's commands run in order in a copy of examples/, each once: a step's
    test runs every earlier step not run yet (in order, only its own)."""

    def __init__(self, work):
        self.work, self.cmds, self.results = work, walkthrough_commands(), []

    def upto(self, i: int):
        while len(self.results) <= i:
            args = self.cmds[len(self.results)]
            self.results.append(self._run(args))
        return self.cmds[i], self.results[i]

    def _run(self, args):
        if args[0] != "hil":
            return run_cli(*args, cwd=self.work)
        elf = self.work / "build" / "second_motor_fw_stm32f4" / "second_motor_fw.elf"
        with qemu_on_a_pty(elf, "stm32f4") as (_, dev):
            return run_cli(*[dev if a == "/dev/ttyACM0" else a for a in args],
                           cwd=self.work)


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    d = tmp_path_factory.mktemp("walk")
    shutil.copytree(ROOT / "examples", d / "examples")
    for folder in walkthrough_folders():
        (d / folder).mkdir(parents=True, exist_ok=True)
    before = qemu_pids()
    yield Walk(d)
    assert qemu_pids() <= before                    # hil left no qemu behind


@pytest.mark.parametrize("i", range(len(walkthrough_commands())))
def test_the_walkthrough_step_runs(walk, i):
    args, r = walk.upto(i)
    assert r.returncode == 0, f"tpgen {' '.join(args)}:\n{r.stdout}\n{r.stderr}"
    _check(i, args, r, walk.work)


def test_the_walkthrough_leaves_the_folder_it_runs_in_clean(walk):
    """Issue 22, item 15: run from the repository's root, the block writes only under
    build/ (the identify snippet included), so the root stays as it was."""
    walk.upto(len(walk.cmds) - 1)
    assert sorted(p.name for p in walk.work.iterdir()) == ["build", "examples"]
