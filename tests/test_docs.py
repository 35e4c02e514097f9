"""The README and the docs/ pages: the README's example runs, every relative link (and #anchor) points at
something that exists, no page sends users to ../shared/ (which they do not have), and the examples and
notebooks import names that ``jaxsph`` exports."""
from __future__ import annotations

import ast
import importlib.util
import json
import math
import re
import unicodedata
from pathlib import Path

import numpy as np
import pytest

import jaxsph

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = [README] + sorted((ROOT / "docs").glob("*.md"))
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))

LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")      # [text](target); images excluded
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)


def _prose(text: str) -> str:
    """The text outside fenced code blocks (links inside code are code)."""
    return FENCE.sub("", text)


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, markup and punctuation dropped, spaces to hyphens."""
    s = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip()).lower()
    s = "".join(c for c in s if c in " -_" or unicodedata.category(c)[0] in "LN")
    return s.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    return {_slug(m.group(1)) for m in re.finditer(r"^#{1,6}\s+(.*)$", _prose(path.read_text()), re.M)}


def test_readme_is_short_and_starts_with_the_two_commands():
    text = README.read_text()
    assert len(text.splitlines()) <= 150
    first = FENCE.search(text)
    assert first.group(1) == "bash"
    assert 'pip install -e ".[test]" && python -m jaxsph run sod --out out/sod' in first.group(2)
    assert "python -m pytest -q --nbmake -n 2 --dist loadfile" in first.group(2)


def test_readme_example_runs():
    """The first ```python block of the README, executed as a user would paste it."""
    blocks = [body for lang, body in FENCE.findall(README.read_text()) if lang == "python"]
    assert blocks, "README.md has no python example"
    code = blocks[0]
    assert len(code.strip().splitlines()) <= 12, "the README's example should stay about ten lines"
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)
    final = ns["snapshots"][-1]
    assert final.time == np.asarray(0.2, final.time.dtype)    # simulate lands the last step on the output time
    # a Sod tube's density stays between its right and left states (0.125 and 1); the SPH profile is
    # smoothed over a few h and overshoots by a few per cent at this resolution, not by 20 %
    assert math.isfinite(float(final.rho.sum()))
    assert 0.1 < float(final.rho.min()) and float(final.rho.max()) < 1.2


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    """Every relative link of README.md and docs/*.md names an existing file, and its #anchor a heading there.
    (docs/architecture.md, docs/configuration.md and docs/neighbours.md are written by other parts of issue 20.)"""
    bad = []
    for target in LINK.findall(_prose(page.read_text())):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):      # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        path = (page.parent / file).resolve() if file else page
        if not path.exists():
            bad.append(f"{target}: no file {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}")
        elif anchor and path.suffix == ".md" and anchor not in _anchors(path):
            bad.append(f"{target}: no heading #{anchor} in {path.name}")
    assert not bad, f"{page.name}: " + "; ".join(bad)


def test_no_page_points_at_shared():
    """Users have the repository, not the project's ../shared/ folder."""
    files = PAGES + NOTEBOOKS + [ROOT / "docs" / "figures.py"]
    assert [str(p.relative_to(ROOT)) for p in files if "../shared" in p.read_text()] == []


def _jaxsph_imports(code: str):
    """(module, names) of each ``from jaxsph... import ...`` statement in ``code``."""
    for node in ast.walk(ast.parse(code)):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module.split(".")[0] == "jaxsph":
            yield node.module, [a.name for a in node.names]


def _code_blocks():
    for page in PAGES:
        for lang, body in FENCE.findall(page.read_text()):
            if lang == "python":
                yield str(page.relative_to(ROOT)), body
    for nb in NOTEBOOKS:
        for cell in json.loads(nb.read_text())["cells"]:
            if cell["cell_type"] == "code":
                src = cell["source"]
                yield str(nb.relative_to(ROOT)), src if isinstance(src, str) else "".join(src)


def test_examples_import_public_names():
    """``from jaxsph import X`` in the docs and notebooks names a public name (``jaxsph.__all__``) or a
    submodule; ``from jaxsph.mod import X`` names a module that exists (no jax is imported to check)."""
    bad = []
    for where, code in _code_blocks():
        for module, names in _jaxsph_imports(code):
            if module != "jaxsph":
                if importlib.util.find_spec(module) is None:
                    bad.append(f"{where}: no module {module}")
                continue
            for name in names:
                if name not in jaxsph.__all__ and importlib.util.find_spec(f"jaxsph.{name}") is None:
                    bad.append(f"{where}: jaxsph has no public name {name}")
    assert not bad, "; ".join(bad)
