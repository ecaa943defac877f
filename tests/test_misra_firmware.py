"""The hand-written firmware (firmware/*.c, *.h, boards/*/board.c, board.h) under
cppcheck's MISRA C:2012 addon, cppcheck --enable=all and the Clang static analyzer, in
every configuration it is built in; the MISRA findings must be exactly firmware/README.md's
deviation record."""

import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from tpgen.codegen.manifest import Module
from tpgen.target.boards import load_board
from tpgen.target.drive import (DRIVE_HEADER, drive_plan, module_drive_config,
                                render_drive_header)
from tpgen.target.firmware import firmware_source_dir, render_glue_header
from tpgen.verify.misra import (compare_record, compare_record_by_file, misra_rules_by_file,
                               run_cppcheck, scan_build)

from .conftest import run_cli

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "dc_servo_integral.toml"

pytestmark = [
    pytest.mark.skipif(
        any(shutil.which(t) is None for t in ("cppcheck", "scan-build", "clang", "make")),
        reason="cppcheck, scan-build (clang-tools), clang or make not on PATH"),
    # one worker: the union test (last) reuses the configurations' analyses
    pytest.mark.xdist_group("misra_firmware")]

#: (board, HAL, SEMIHOSTING, TICK_LIMIT, BOARD_DEFS, module): every way the firmware is
#: built. The STM32F4 never uses semihosting; the skeleton self-test is TICK_LIMIT;
#: "integral" is a module with a reference input (CTRL_NR = 1), which compiles the
#: reference paths of main.c and hal_pil_uart.c; "observer" a module with a TP observer
#: (the walk-through motor with [sensors]), which compiles the observer's tick of main.c
#: and the sensor words of both HALs; "drive" the drive HAL (hal_drive.c with the drive
#: plan's tpgen_drive.h) around that module, on the generic board and the Nucleo;
#: "bench" that module with [drive] bench = true (bench.c, BENCH=1); "index" the bench
#: with the encoder's index (encoder_index = true: TIM2's 32-bit capture on the generic
#: board, TIM3's 16-bit one, extended, on the Discovery).
CONFIGS = [
    ("mps2-an386", "pil", 1, None, "", "preset"),
    ("mps2-an386", "pil", 0, None, "", "preset"),
    ("mps2-an386", "skeleton", 0, None, "", "preset"),
    ("mps2-an386", "skeleton", 1, 100, "", "preset"),
    ("stm32f4", "pil", 0, None, "", "preset"),
    ("stm32f4", "pil", 0, None, "-DSTM32_USART=2", "preset"),
    ("stm32f4", "skeleton", 0, None, "", "preset"),
    ("stm32f4", "skeleton", 0, 100, "", "preset"),
    ("mps2-an386", "pil", 1, None, "", "integral"),
    ("stm32f4", "skeleton", 0, None, "", "integral"),
    ("mps2-an386", "pil", 1, None, "", "observer"),
    ("stm32f4", "pil", 0, None, "", "observer"),
    ("stm32f4", "skeleton", 0, None, "", "observer"),
    ("stm32f4", "drive", 0, None, "", "observer"),
    ("nucleo-f446re", "drive", 0, None, "", "observer"),
    ("stm32f4", "drive", 0, None, "", "bench"),
    ("stm32f4", "drive", 0, None, "", "index"),
    ("stm32f4-discovery", "drive", 0, None, "", "index"),
    ("nucleo-f446re", "pil", 0, None, "", "preset"),
    ("stm32f4-discovery", "pil", 0, None, "", "preset"),
]

#: scan-build compiles for the target, as the firmware is built.
SCAN_CFLAGS = ("-std=c99", "-O2", "--target=arm-none-eabi", "-mcpu=cortex-m4", "-mthumb",
               "-mfloat-abi=soft", "-ffreestanding")


def config_id(c) -> str:
    board, hal, semi, ticks, defs, module = c
    return "-".join(filter(None, [board, hal, f"semi{semi}", ticks and f"ticks{ticks}",
                                  defs.replace("-D", ""), module]))


# ------------------------------------------------------------------ helpers


def deviation_record(readme: Path) -> list[dict]:
    """The rows of the table under "### Deviation record" in firmware/README.md:
    {"rule", "reason", "where", "file", "count"}; ``file`` is the first `path` of
    the where column, relative to firmware/."""
    text = readme.read_text()
    m = re.search(r"^### Deviation record\n(.*?)(?=^#|\Z)", text, re.M | re.S)
    assert m, f"{readme}: no '### Deviation record' section"
    rows = [ln for ln in m.group(1).splitlines() if ln.startswith("|")]
    head = [c.strip() for c in rows[0].strip("|").split("|")]
    assert head == ["rule", "reason", "where", "count"], head
    assert set(rows[1].replace("|", "").split()) <= {"---"}
    out = []
    for ln in rows[2:]:
        cells = [c.strip() for c in ln.strip().strip("|").split("|")]
        assert len(cells) == 4, ln
        rule, reason, where, count = cells
        f = re.match(r"`([^`]+)`", where)
        assert re.fullmatch(r"\d+\.\d+", rule) and f and reason, ln
        out.append({"rule": rule, "reason": reason, "where": where, "file": f.group(1),
                    "count": int(count)})
    return out


def build_inputs(fw: Path, glue: Path, module: Module, board, hal, semi, ticks, defs,
                 bench: bool = False):
    """The sources and -I / -D of one build, from the Makefile itself (print-sources)."""
    out = subprocess.run(
        ["make", "-s", "--no-print-directory", "-f", str(fw / "Makefile"), "print-sources",
         f"NAME={module.name}", f"MODULE_DIR={module.dir}", f"GLUE_DIR={glue}",
         f"HAL={hal}", f"SEMIHOSTING={semi}", f"TICK_LIMIT={ticks or ''}",
         f"BOARD={board}", f"BOARD_DEFS={defs}", f"BENCH={int(bench)}"],
        capture_output=True, text=True, check=True).stdout
    kv = dict(ln.split("=", 1) for ln in out.splitlines() if "=" in ln)
    flags = shlex.split(kv["CPPFLAGS"])
    return (kv["SRCS"].split(), [f[2:] for f in flags if f.startswith("-I")],
            [f[2:] for f in flags if f.startswith("-D")])


def analyse(fw: Path, config, modules, glue_root: Path, *, scan: bool = False):
    """(the findings in ``fw``'s files, the scan-build bugs) of one configuration."""
    board, hal, semi, ticks, defs, which = config
    module = modules[which]
    glue = glue_root / f"{board}-{which}"
    if not (glue / "tpgen_glue.h").is_file():
        glue.mkdir(parents=True, exist_ok=True)
        (glue / "tpgen_glue.h").write_text(render_glue_header(module, load_board(board)))
    bench = False
    if hal == "drive":                   # the drive plan's header, as build_firmware writes it
        b = load_board(board)
        plan = drive_plan(module, b, module_drive_config(module))
        (glue / DRIVE_HEADER).write_text(render_drive_header(plan, module, b))
        bench = plan.bench
    srcs, incs, dfs = build_inputs(fw, glue, module, board, hal, semi, ticks, defs, bench)
    # the generated module and glue are checked with the generated code, not here
    findings = [f for f in run_cppcheck(srcs, include_dirs=incs, defines=dfs)
                if Path(f.file).resolve().is_relative_to(fw)]
    bugs = scan_build(srcs, include_dirs=incs, defines=dfs, cflags=SCAN_CFLAGS) if scan else []
    return findings, bugs


# ------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def modules(dsp_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("misra_int") / "dc_servo_i"
    r = run_cli("emit", EXAMPLE, "--target", "dsp", "-o", d)
    assert r.returncode == 0, r.stderr
    cfg = tmp_path_factory.mktemp("misra_obs") / "my_motor.toml"
    cfg.write_text((ROOT / "examples" / "my_motor_tuned.toml").read_text()
                   + "\n[sensors]\nobserver_decay_rate = 1000.0\nencoder_cpr = 2000\n")
    o = cfg.parent / "my_motor"
    r = run_cli("emit", cfg, "--target", "dsp", "-o", o)
    assert r.returncode == 0, r.stderr
    cfg_b = cfg.parent / "my_motor_bench.toml"
    cfg_b.write_text(cfg.read_text() + "\n[drive]\nbench = true\n")
    ob = cfg.parent / "my_motor_bench"
    r = run_cli("emit", cfg_b, "--target", "dsp", "-o", ob)
    assert r.returncode == 0, r.stderr
    cfg_i = cfg.parent / "my_motor_index.toml"
    cfg_i.write_text(cfg.read_text() + "\n[drive]\nbench = true\nencoder_index = true\n")
    oi = cfg.parent / "my_motor_index"
    r = run_cli("emit", cfg_i, "--target", "dsp", "-o", oi)
    assert r.returncode == 0, r.stderr
    return {"preset": Module.from_dir(dsp_dir), "integral": Module.from_dir(d),
            "observer": Module.from_dir(o), "bench": Module.from_dir(ob),
            "index": Module.from_dir(oi)}


@pytest.fixture(scope="module")
def analysis(modules, tmp_path_factory):
    """config id -> (findings, scan-build bugs), each configuration analysed on first
    use: a per-configuration test pays for its own (about 3 s), the union test after
    them (last in this module, which runs on one worker) finds them all done."""
    fw = firmware_source_dir().resolve()
    glue = tmp_path_factory.mktemp("misra_glue")
    done: dict = {}

    def of(config):
        key = config_id(config)
        if key not in done:
            done[key] = analyse(fw, config, modules, glue, scan=True)
        return done[key]
    return of


# ------------------------------------------------------------------ tests


def test_the_record_parses():
    record = deviation_record(firmware_source_dir() / "README.md")
    fw = firmware_source_dir()
    assert {d["rule"] for d in record} >= {"11.4"}
    for d in record:
        assert (fw / d["file"]).is_file(), d["where"]
        assert d["count"] > 0 and len(d["reason"]) > 20


@pytest.mark.parametrize("config", CONFIGS, ids=config_id)
def test_no_other_cppcheck_finding(analysis, config):
    findings, _ = analysis(config)
    assert [str(f) for f in findings if f.rule is None] == []


@pytest.mark.parametrize("config", CONFIGS, ids=config_id)
def test_no_clang_analyzer_bug(analysis, config):
    _, bugs = analysis(config)
    assert bugs == []


def test_reset_handler_loops_over_lengths_not_pointer_comparisons():
    """The fixed cppcheck error (comparePointers: _sdata < _edata are different objects):
    the copy and the zeroing loop over word counts computed from integer addresses."""
    text = (firmware_source_dir() / "startup.c").read_text()
    body = text[text.index("void Reset_Handler(void)\n{"):]
    body = body[:body.index("\n}\n")]
    assert "words_between(data_start, (uintptr_t)&_edata)" in body
    assert not re.search(r"<\s*&_e(data|bss)", body)


def test_the_inline_suppressions_are_the_documented_ones():
    """run_cppcheck passes --inline-suppr: the firmware's only suppressions are of
    unusedFunction (and of the suppression then unmatched, in the configurations that
    do call it) on the two functions firmware/README.md names, whose callers cppcheck
    cannot see in some configurations."""
    fw = firmware_source_dir()
    found = {}
    for f in sorted(fw.rglob("*.[ch]")):
        lines = f.read_text().splitlines()
        for i, ln in enumerate(lines):
            m = re.search(r"cppcheck-suppress\s+(\w+)", ln)
            if m:
                after = next(x for x in lines[i + 1:] if "cppcheck-suppress" not in x)
                name = re.search(r"(\w+)\(", after).group(1)
                found.setdefault((f.relative_to(fw).as_posix(), name), []).append(m.group(1))
    pair = ["unusedFunction", "unmatchedSuppression"]
    assert found == {("fault.c", "fault_entry"): pair, ("pil_frame.c", "pil_uart_init"): pair}
    text = (fw / "README.md").read_text()
    section = text[text.index("## MISRA C:2012 and static analysis"):]
    assert "`fault_entry()` (`fault.c`)" in section and "`pil_uart_init()` (`pil_frame.c`)" in section


def test_the_check_can_fail(modules, tmp_path):
    """A copy of the firmware with a violation added, and one with the old startup loop,
    is caught; so is a record line that no longer applies."""
    fw = tmp_path / "firmware"
    shutil.copytree(firmware_source_dir(), fw, ignore=shutil.ignore_patterns("__pycache__"))
    fw = fw.resolve()
    record = deviation_record(fw / "README.md")
    config = ("mps2-an386", "pil", 0, None, "", "preset")
    clean, _ = analyse(fw, config, modules, tmp_path / "glue")
    # this configuration alone: the record, restricted to what it finds, matches (one
    # entry per rule and file: the record may give a file's findings of a rule in rows)
    seen = misra_rules_by_file(clean, fw)
    first = {}
    for d in record:
        first.setdefault((d["rule"], d["file"]), d)
    own = [dict(d, count=seen[k]) for k, d in first.items() if seen[k]]
    assert compare_record(clean, own) == [] and compare_record_by_file(clean, own, fw) == []
    # a deviation recorded that is not there
    stale = own + [{"rule": "17.8", "reason": "-", "where": "`main.c`", "file": "main.c",
                    "count": 1}]
    assert compare_record(clean, stale) == ["rule 17.8: in the deviation record (1) but "
                                            "not found"]
    # a violation added: an if without braces and a second return (15.6, 15.5)
    src = fw / "pil_frame.c"
    src.write_text(src.read_text() + "\nuint32_t pil_extra(uint32_t v);\n"
                   "uint32_t pil_extra(uint32_t v)\n{\n    if (v > 1u)\n        return 1u;\n"
                   "    return v;\n}\n")
    (fw / "main.c").write_text((fw / "main.c").read_text().replace(
        "    fw_tick_count++;\n", "    fw_tick_count += pil_extra(1u);\n"))
    added, _ = analyse(fw, config, modules, tmp_path / "glue")
    problems = compare_record(added, own)
    assert any(p.startswith("rule 15.6: 1 finding(s) not in the deviation record: "
                            f"{src}:") for p in problems), problems
    assert any(p.startswith("rule 15.5: ") for p in problems), problems
    # the old Reset_Handler: cppcheck's comparePointers error comes back
    st = fw / "startup.c"
    text = st.read_text()
    a = text.index("void Reset_Handler(void)\n{")
    b = text.index("\n}\n", a) + 3
    st.write_text(text[:a] + "void Reset_Handler(void)\n{\n"
                  "    uint32_t *src = &_sidata;\n    uint32_t *dst = &_sdata;\n"
                  "    while (dst < &_edata) {\n        *dst = *src;\n        dst++;\n"
                  "        src++;\n    }\n    fw_exit(main());\n}\n" + text[b:])
    old, _ = analyse(fw, config, modules, tmp_path / "glue")
    assert any(f.id == "comparePointers" and f.file.endswith("startup.c") for f in old), \
        [str(f) for f in old if f.rule is None]


def test_misra_findings_are_the_deviation_record(analysis):
    """Every configuration's findings, together (a line found in several counts once),
    are exactly the record: rule by rule (compare_record) and file by file."""
    fw = firmware_source_dir().resolve()
    record = deviation_record(fw / "README.md")
    union = sorted({f for c in CONFIGS for f in analysis(c)[0] if f.rule is not None})
    assert compare_record(union, record) == []
    assert compare_record_by_file(union, record, fw) == []
