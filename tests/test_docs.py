"""The README is a short guide and the documentation holds together: the README has at most 250
lines, every relative link of the README and of docs/*.md resolves (to a file, and to a heading of
it where the link names one), and the README's client example runs on a real cache."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def anchors(page: Path) -> set[str]:
    """GitHub's anchors of the headings of a markdown page (lower case, punctuation dropped but
    ``-`` and ``_``, spaces to ``-``)."""
    out = set()
    for line in page.read_text().splitlines():
        if m := re.match(r"^#{1,6} (.*)", line):
            slug = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
            out.add(slug)
    return out


def test_the_readme_is_short():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 250


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_resolves(page):
    broken = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"^[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            broken.append(f"{target}: no such file")
        elif anchor and file.suffix == ".md" and anchor not in anchors(file):
            broken.append(f"{target}: no heading #{anchor}")
    assert not broken, broken


def test_the_anchor_rule_by_hand(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("# The cache on disk (`riskprep build`)\n## DRF channels (paper sec. III-B)\n")
    assert anchors(page) == {"the-cache-on-disk-riskprep-build", "drf-channels-paper-sec-iii-b"}


@pytest.mark.slow
def test_the_readme_client_example_trains_and_scores_a_planner(toy_cache, tmp_path):
    """The README's client example, run as written on the toy cache: it writes a predictions file
    covering the val samples VAD scores, and prints the L2 that `riskprep eval-plan` gives."""
    text = (ROOT / "README.md").read_text()
    code = text.split("<!-- client-example:begin -->")[1].split("<!-- client-example:end -->")[0]
    code = code.split("```python\n")[1].split("```")[0]
    line = 'cache = "out/mini-c7cc42d12c6a"'
    assert code.count(line) == 1
    (tmp_path / "example.py").write_text(code.replace(line, f"cache = {toy_cache!r}"))
    done = subprocess.run(
        [sys.executable, "example.py"],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    from riskprep.metrics import evaluate_predictions

    scored = evaluate_predictions(toy_cache, tmp_path / "client.parquet", "vad")
    assert done.stdout.strip() == str(scored["L2"])
    assert scored["n_samples"] == scored["n_protocol"] > 0 and scored["L2"]["avg"] > 0
