"""The project's promises to a newcomer: the README's two commands and CI agree."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def quick_start_lines() -> list[str]:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^## Quick start\n+```sh\n(.*?)```", text, flags=re.S | re.M)
    assert m, "README.md must start with a 'Quick start' section holding a sh block"
    return [ln for ln in m.group(1).splitlines() if ln.strip()]


def test_readme_starts_with_quick_start():
    text = (ROOT / "README.md").read_text()
    sections = re.findall(r"^## (.+)$", text, flags=re.M)
    assert sections[0] == "Quick start"
    assert len(quick_start_lines()) == 2


def test_ci_runs_the_readme_test_line():
    test_line = quick_start_lines()[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert test_line in ci


def test_eprecon_does_not_import_the_runtime():
    # Layering: the method never depends on the streaming runtime or its recorders.
    banned = re.compile(r"^\s*(from|import)\s+(pipeline|rerun|mcap)\b", flags=re.M)
    offenders = [str(p.relative_to(ROOT)) for p in (ROOT / "eprecon").rglob("*.py")
                 if banned.search(p.read_text())]
    assert offenders == []
