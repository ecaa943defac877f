"""The documentation site (docs/, issue 21 item 5): the README stays short and links into
it, every figure a page quotes is one docs/figures.py measures (no hand-written figure,
so none can go stale), every page is in the table of contents, and the API page of
tpgen.tp documents every module of the package. `make docs` (CI) builds the site with
warnings as errors; these checks fail without a build."""

import importlib.util
import re

import pytest

from .conftest import ROOT

DOCS = ROOT / "docs"
PAGES = sorted(DOCS.glob("*.md")) + sorted((DOCS / "api").glob("*.md"))

_spec = importlib.util.spec_from_file_location("docs_figures", DOCS / "figures.py")
figures = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(figures)


def test_the_readme_is_short_and_links_every_page():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(readme.splitlines()) <= 250
    linked = set(re.findall(r"\]\((docs/[^)#]+\.md)\)", readme))
    pages = {p.relative_to(ROOT).as_posix() for p in PAGES} - {"docs/index.md",
                                                               "docs/firmware_sources.md"}
    assert pages - linked == set()
    assert linked - {p.relative_to(ROOT).as_posix() for p in PAGES} == set()


@pytest.mark.parametrize("stale", [
    "kept 1 -> 2", "9.8·10⁻⁶", "0.0457 V", "Against v2", "was 57", "202.7125",
    "v2 firmware", "Before this change", "3 600 B flash",
])
def test_no_stale_figure_or_changelog_text(stale):
    for page in PAGES + [ROOT / "README.md", ROOT / "firmware" / "README.md"]:
        assert stale not in page.read_text(encoding="utf-8"), page


def test_every_inline_figure_is_measured():
    """A page's {{ name }} is a figure some job of docs/figures.py produces."""
    produced = {k for keys in figures.KEYS.values() for k in keys}
    used = {m for p in PAGES for m in re.findall(r"\{\{\s*(\w+)\s*\}\}", p.read_text())}
    assert used and used - produced == set()


def test_every_generated_include_is_written_by_the_script():
    source = (DOCS / "figures.py").read_text()
    for page in PAGES:
        for name in re.findall(r"_generated/([\w.]+)", page.read_text()):
            assert f'"{name}"' in source, f"{page.name}: _generated/{name}"


def test_every_page_is_in_the_table_of_contents():
    index = (DOCS / "index.md").read_text()
    toc = set(re.findall(r"^([\w/]+)$", index, re.M))
    assert {p.relative_to(DOCS).with_suffix("").as_posix() for p in PAGES} - {"index"} == toc


def test_the_tp_api_page_documents_every_module_of_tpgen_tp():
    page = (DOCS / "api" / "tp.md").read_text()
    modules = {f"tpgen.tp.{p.stem}" for p in (ROOT / "tpgen" / "tp").glob("*.py")
               if not p.stem.startswith("_")}
    assert modules == set(re.findall(r"automodule:: (tpgen\.tp\.\w+)", page))


def test_the_guide_includes_the_readme_walkthrough():
    readme = (ROOT / "README.md").read_text()
    guide = (DOCS / "guide.md").read_text()
    for marker in ("<!-- walkthrough:begin -->", "<!-- walkthrough:end -->"):
        assert readme.count(marker) == 1 and marker in guide


def test_the_docstring_bars_are_escaped_for_rest():
    """docs/docstring_rest.py: |x| is an absolute value, not a substitution; a simple
    table whose text runs into a column gap becomes a literal block."""
    spec = importlib.util.spec_from_file_location("docs_rest", DOCS / "docstring_rest.py")
    conf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(conf)
    assert conf._escape_bars("max |u_C − u_float| per sample") == \
        r"max \|u_C − u_float\| per sample"
    assert conf._escape_bars(">>> abs(x) | 1") == ">>> abs(x) | 1"
    bad = ["===  ===", "ab   cd", "abcdefg  x", "===  ==="]
    assert conf._literal_bad_tables(bad)[0] == "::"
    good = ["===  ===", "ab   cd", "===  ==="]
    assert conf._literal_bad_tables(good) == good
