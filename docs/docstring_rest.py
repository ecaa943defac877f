"""A Sphinx extension of tpgen's docs (``docs/conf.py`` loads it): docstrings as reST.

The docstrings write |x| for an absolute value and norms, which reST would read as a
substitution reference, and a few simple tables let a cell run into the column gap.
Both are plain text on purpose (they read well under help()), so they are escaped here
rather than in the code.
"""

from __future__ import annotations

import re

_SIMPLE_BORDER = re.compile(r"^\s*=+( +=+)+\s*$")


def _escape_bars(line: str) -> str:
    stripped = line.strip()
    if stripped.startswith((">>>", "...", "+-", "+=")) or (
            stripped.startswith("|") and stripped.endswith("|") and stripped.count("|") > 2):
        return line                           # code, or a grid table's row
    return re.sub(r"(?<!\\)\|", r"\\|", line)


def _table_gaps(border: str) -> list[int]:
    """Column positions between the ``=`` runs of a simple table's border (the last
    column may run on, so nothing after it counts)."""
    runs = [m.span() for m in re.finditer(r"=+", border)]
    return [c for (_, a), (b, _) in zip(runs, runs[1:]) for c in range(a, b)]


def _malformed(rows: list[str], gaps: list[int]) -> bool:
    return any(c < len(r) and r[c] != " " for r in rows if not _SIMPLE_BORDER.match(r)
               for c in gaps)


def _literal_bad_tables(lines: list[str]) -> list[str]:
    """A simple table whose text runs into a column gap becomes a literal block."""
    out, i = [], 0
    while i < len(lines):
        if not _SIMPLE_BORDER.match(lines[i]):
            out.append(lines[i])
            i += 1
            continue
        j = i + 1
        borders = 1
        while j < len(lines) and lines[j].strip() and borders < 3:
            borders += bool(_SIMPLE_BORDER.match(lines[j]))
            j += 1
        block = lines[i:j]
        if _malformed(block, _table_gaps(lines[i])):
            indent = lines[i][: len(lines[i]) - len(lines[i].lstrip())]
            out += [indent + "::", ""] + ["    " + b for b in block] + [""]
        else:
            out += block
        i = j
    return out


def _docstring_as_rest(app, what, name, obj, options, lines):
    fixed = _literal_bad_tables([_escape_bars(ln) for ln in lines])
    lines[:] = fixed


def setup(app):
    app.connect("autodoc-process-docstring", _docstring_as_rest, priority=400)
    return {"parallel_read_safe": True}
