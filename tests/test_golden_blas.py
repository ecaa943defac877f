"""The same bytes on every machine (issue 21, item 1): the golden comparison
(tests/test_golden.py) passes under several OpenBLAS kernels and thread counts. The
generated C and headers must be byte-identical; the manifests equal as JSON with floats
to 1e-12 (the design's last digits depend on the kernel). Before the host target printed
canonical values (tpgen.codegen.plan.canonical) the host gains' last digits differed:
Prescott failed both golden configs, SkylakeX one."""

import os
import subprocess
import sys

import pytest

from .conftest import ROOT


def _cpu_flags() -> set:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


FLAGS = _cpu_flags()
KERNELS = ["Prescott"] + (["Haswell"] if "avx2" in FLAGS else []) \
    + (["SkylakeX"] if "avx512f" in FLAGS else [])
RUNS = [(k, t) for k in KERNELS for t in (1, 2)]


@pytest.mark.parametrize("kernel,threads", RUNS)
def test_golden_files_under_a_kernel_and_thread_count(kernel, threads):
    env = dict(os.environ, OPENBLAS_CORETYPE=kernel, OPENBLAS_NUM_THREADS=str(threads),
               OMP_NUM_THREADS=str(threads))
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "-p", "no:xdist", str(ROOT / "tests" / "test_golden.py")],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "2 passed" in r.stdout
