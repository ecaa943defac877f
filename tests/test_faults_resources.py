"""Resources a run may take or leave behind (issue 22, item 8).

* ``--jobs`` is bounded by this machine's cores and memory (``--jobs 1024`` was 94 GB
  of workers on 2 cores);
* a measurement file is read by a vectorised parser (a 64 MiB CSV took 73 s and
  0.98 GB), and a steady-state file of more runs than a fit takes is refused;
* a ``kill -9`` leaves no ``tpgen-pil-*`` folder that the next run does not remove, and
  no compiler, make or simulator it started.

The kill scenarios run tpgen in a subprocess and watch only the processes that
subprocess started (other runs on this machine may compile or run qemu meanwhile).
"""

import pytest

from tpgen import cli as tpgen_cli
from tpgen.errors import InputError
from tpgen.verify import sweep


# -- --jobs -------------------------------------------------------------------------------

@pytest.fixture
def machine(monkeypatch):
    """Pretend this process may use ``cores`` cores and ``gib`` GiB of memory."""
    def set_(cores, gib):
        monkeypatch.setattr(sweep, "default_jobs", lambda: cores)
        monkeypatch.setattr(sweep, "_memory_bytes", lambda: int(gib * 2**30))
    return set_


@pytest.mark.parametrize("cores, gib, bound", [(2, 24, 8), (64, 1, 10), (1, 0.05, 1)])
def test_jobs_beyond_the_machine_is_one_line_naming_the_bound(machine, capsys, tmp_path,
                                                              cores, gib, bound):
    machine(cores, gib)
    for jobs in (bound + 1, 1024):
        rc = tpgen_cli.main(["sil", str(tmp_path), "--sweep", "2", "--jobs", str(jobs)])
        out, err = capsys.readouterr()
        assert rc == 2 and out == "" and err.count("\n") == 1, err
        assert err.startswith("tpgen: error: arguments: argument --jobs: must be an "
                              f"integer between 1 and {bound} ("), err
        assert f"of the {cores} this process may use" in err and f"got '{jobs}'" in err


def test_jobs_at_the_bound_is_taken(machine, capsys, tmp_path):
    machine(2, 24)
    rc = tpgen_cli.main(["sil", str(tmp_path / "none"), "--sweep", "2", "--jobs", "8"])
    err = capsys.readouterr().err
    assert rc == 2 and "--jobs" not in err and "none" in err, err   # the module's error


def test_execute_refuses_more_workers_than_the_bound(machine):
    machine(2, 24)
    with pytest.raises(InputError, match=r"between 1 and 8 .*got 9") as e:
        sweep.execute(None, 10, jobs=9)        # refused before the spec is looked at
    assert e.value.key == "--jobs"


def test_the_bound_follows_cores_and_memory(machine):
    machine(2, 24)
    assert sweep.max_jobs() == 2 * sweep.WORKERS_PER_CORE
    machine(64, 2)
    assert sweep.max_jobs() == (2 << 30) // sweep.WORKER_BYTES == 20
