"""Verify stage: MISRA C:2012 and static analysis of C sources.

The checker is cppcheck (``--enable=all``) with its MISRA C:2012 addon: one run over a
set of sources checked together as one program (so that ``unusedFunction`` sees the
callers), its XML report parsed into :class:`Finding` s. A deviation record —
``[{"rule", "reason", "where", "count"}]``, the manifest's ``misra.deviations`` and
``firmware/README.md``'s table — is true when the MISRA findings match it exactly, rule
by rule: :func:`compare_record` names every rule found more or fewer times than the
record says, so a new finding fails and so does a record entry that no longer applies.

The Clang static analyzer (:func:`scan_build`) runs ``scan-build clang -c`` on each
source and returns the bugs it reports (none for clean code).

cppcheck and scan-build are optional tools (Debian ``cppcheck``, ``clang-tools``); a
missing one is a :class:`tpgen.errors.BuildError` naming the package.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from ..errors import BuildError
from ..util import scratch_folder

__all__ = ["Finding", "misra_rules_by_file", "compare_record_by_file", "cppcheck_version", "checker_name", "run_cppcheck",
           "run_configurations", "misra_rules",
           "compare_record", "scan_build", "TOOL_MESSAGES"]

#: cppcheck messages about the run itself, not the code: the system headers it does not
#: read (it knows the standard library from its own ``std.cfg``) and its summary of the
#: checkers it ran.
TOOL_MESSAGES = frozenset({"missingIncludeSystem", "checkersReport"})

_MISRA_ID = re.compile(r"misra-c2012-(\d+\.\d+)$")


@dataclass(frozen=True, order=True)
class Finding:
    """One cppcheck finding: ``rule`` is the MISRA C:2012 rule ("10.1") for the addon's
    findings, else ``None``; ``id`` is cppcheck's id (``misra-c2012-10.1``,
    ``shiftTooManyBitsSigned``)."""
    file: str
    line: int
    id: str
    severity: str
    message: str

    @property
    def rule(self) -> str | None:
        m = _MISRA_ID.match(self.id)
        return m.group(1) if m else None

    def __str__(self) -> str:
        if self.rule:            # the addon's text without --rule-texts says nothing more
            return f"{self.file}:{self.line}: MISRA C:2012 rule {self.rule}"
        return f"{self.file}:{self.line}: {self.severity} [{self.id}]: {self.message}"


def _tool(name: str, package: str) -> str:
    path = shutil.which(name)
    if path is None:
        raise BuildError(f"{name}: not found: install the Debian package {package}")
    return path


def cppcheck_version() -> str:
    """``"2.10"`` (the installed cppcheck's version)."""
    out = subprocess.run([_tool("cppcheck", "cppcheck"), "--version"], capture_output=True,
                         text=True, check=True).stdout
    m = re.search(r"(\d+(?:\.\d+)+)", out)
    return m.group(1) if m else out.strip()


def checker_name() -> str:
    """What the manifest's ``misra.checker`` names: the tool, version and addon."""
    return f"cppcheck {cppcheck_version()} --enable=all --std=c99 --addon=misra"


def run_cppcheck(sources: Sequence[str | os.PathLike], *,
                 include_dirs: Iterable[str | os.PathLike] = (),
                 defines: Iterable[str] = (), misra: bool = True,
                 std: str = "c99", timeout: float = 600.0) -> list[Finding]:
    """Run ``cppcheck --enable=all --std=c99 [--addon=misra]`` over ``sources`` (checked
    together) and return its findings, sorted, without :data:`TOOL_MESSAGES`.

    ``defines`` are ``NAME`` or ``NAME=VALUE`` (``-D``); with any define cppcheck checks
    that one configuration only. The file names in the findings are as given.
    """
    exe = _tool("cppcheck", "cppcheck")
    with scratch_folder("tpgen-cppcheck-") as tmp:
        cmd = [exe, "--enable=all", f"--std={std}", "--xml", "--quiet",
               f"--cppcheck-build-dir={tmp}", "--inline-suppr", "--error-exitcode=0"]
        if misra:
            cmd.append("--addon=misra")
        cmd += [f"-I{d}" for d in include_dirs] + [f"-D{d}" for d in defines]
        cmd += [str(s) for s in sources]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        last = ((proc.stderr or proc.stdout).strip().splitlines() or ["?"])[-1]
        raise BuildError(f"cppcheck: failed (status {proc.returncode}): {last}")
    return _parse(proc.stderr)


def run_configurations(sources: Sequence[str | os.PathLike],
                       configurations: Iterable[Iterable[str]], *,
                       include_dirs: Iterable[str | os.PathLike] = (),
                       misra: bool = True, std: str = "c99",
                       timeout: float = 600.0) -> list[Finding]:
    """:func:`run_cppcheck` once per configuration (each a list of ``defines``; ``()``
    is the one cppcheck picks without any) and the union of the findings, sorted: a
    finding on the same line in two configurations counts once.

    A module with a target path (``__ARM_FEATURE_DSP``: inline asm) and a portable C
    path is checked in both, e.g. ``[(), ("__ARM_FEATURE_DSP",)]``.
    """
    include_dirs = list(include_dirs)
    found: set[Finding] = set()
    for defines in configurations:
        found.update(run_cppcheck(sources, include_dirs=include_dirs, defines=list(defines),
                                  misra=misra, std=std, timeout=timeout))
    return sorted(found)


def _parse(xml_text: str) -> list[Finding]:
    start = xml_text.find("<?xml")
    if start < 0:
        raise BuildError("cppcheck: printed no XML report")
    root = ET.fromstring(xml_text[start:])
    out = []
    for e in root.iter("error"):
        ident = e.get("id", "")
        if ident in TOOL_MESSAGES:
            continue
        loc = e.find("location")
        out.append(Finding(file=loc.get("file", "") if loc is not None else "",
                           line=int(loc.get("line", 0)) if loc is not None else 0,
                           id=ident, severity=e.get("severity", ""),
                           message=e.get("msg", "")))
    return sorted(set(out))


def misra_rules(findings: Iterable[Finding]) -> Counter:
    """How many findings of each MISRA rule: ``Counter({"10.1": 5, ...})``."""
    return Counter(f.rule for f in findings if f.rule is not None)


def compare_record(findings: Iterable[Finding],
                   deviations: Sequence[Mapping]) -> list[str]:
    """The differences between the MISRA findings and a deviation record, one line per
    rule (empty: the record is exact).

    A rule found but not in the record, found more or fewer times than its ``count``,
    or in the record but not found, each gives a line; the lines of a rule found name
    its first findings.
    """
    findings = list(findings)
    found = misra_rules(findings)
    record: Counter = Counter()
    for d in deviations:
        record[str(d["rule"])] += int(d["count"])
    problems = []
    for rule in sorted(set(found) | set(record), key=lambda r: tuple(map(int, r.split(".")))):
        n, want = found.get(rule, 0), record.get(rule, 0)
        if n == want:
            continue
        where = [str(f) for f in findings if f.rule == rule][:3]
        if not want:
            problems.append(f"rule {rule}: {n} finding(s) not in the deviation record: "
                            + "; ".join(where))
        elif not n:
            problems.append(f"rule {rule}: in the deviation record ({want}) but not found")
        else:
            problems.append(f"rule {rule}: {n} finding(s), the deviation record says {want}: "
                            + "; ".join(where))
    return problems


def misra_rules_by_file(findings: Iterable[Finding], root: str | os.PathLike) -> Counter:
    """How many findings of each MISRA rule in each file, the file relative to ``root``:
    ``Counter({("11.4", "startup.c"): 11, ...})``."""
    base = Path(root).resolve()
    return Counter((f.rule, Path(f.file).resolve().relative_to(base).as_posix())
                   for f in findings if f.rule is not None)


def compare_record_by_file(findings: Iterable[Finding], deviations: Sequence[Mapping],
                           root: str | os.PathLike) -> list[str]:
    """:func:`compare_record` file by file: a record whose entries name their ``file``
    (relative to ``root``, as ``firmware/README.md``'s table does) against the findings,
    one line per (rule, file) whose count differs (empty: the record is exact)."""
    found = misra_rules_by_file(findings, root)
    want: Counter = Counter()
    for d in deviations:
        want[(str(d["rule"]), str(d["file"]))] += int(d["count"])
    return [f"rule {r} in {f}: {found[(r, f)]} finding(s), the record says {want[(r, f)]}"
            for r, f in sorted(set(found) | set(want)) if found[(r, f)] != want[(r, f)]]


def scan_build(sources: Sequence[str | os.PathLike], *,
               include_dirs: Iterable[str | os.PathLike] = (),
               defines: Iterable[str] = (),
               cflags: Sequence[str] = ("-std=c99", "-O2"),
               timeout: float = 600.0) -> list[str]:
    """The Clang static analyzer's bugs over ``sources`` (each compiled with
    ``scan-build clang -c``), as ``file:line:col: warning: ...`` lines (empty: clean).
    A source that does not compile is a :class:`tpgen.errors.BuildError`."""
    exe = _tool("scan-build", "clang-tools")
    clang = _tool("clang", "clang")
    flags = list(cflags) + [f"-I{d}" for d in include_dirs] + [f"-D{d}" for d in defines]
    bugs: list[str] = []
    with scratch_folder("tpgen-scan-") as tmp:
        for i, src in enumerate(sources):
            cmd = [exe, "-o", str(Path(tmp) / "report"), "--status-bugs",
                   "-enable-checker", "security", "-enable-checker", "nullability",
                   "-enable-checker", "valist", "-enable-checker", "optin.portability",
                   clang, *flags, "-c", str(src), "-o", str(Path(tmp) / f"{i}.o")]
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
            text = proc.stdout + proc.stderr
            errors = [ln for ln in text.splitlines() if re.search(r":\d+:\d+: (fatal )?error:", ln)]
            if errors or proc.returncode not in (0, 1):
                raise BuildError(f"{src}: does not build under scan-build: "
                                 + (errors or text.strip().splitlines() or ["?"])[0])
            warnings = [ln for ln in text.splitlines() if re.search(r":\d+:\d+: warning:", ln)]
            bugs += warnings
            if proc.returncode == 1 and not warnings:        # a bug without a warning line
                bugs.append(f"{src}: " + next((ln for ln in text.splitlines()
                                               if "bugs found" in ln), "bugs found"))
    return bugs
