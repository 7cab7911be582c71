"""The README's layout section names every module of the packages, and nothing that is gone."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dbc", "sim_ecu", "tuner", "hil_bridge")


def layout_block() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Layout", 1)[1].split("\n## ", 1)[0]
    return section.split("```", 2)[1]


def named_modules(block: str) -> set[str]:
    """``pkg/sub/mod.py`` for every file name the block lists. A line whose first word ends in
    ``/`` is a folder: its files, and those of the more indented lines below it, are in it; a
    line that starts with blanks only continues the line above."""
    names: set[str] = set()
    folders: list[tuple[int, str]] = []
    base = ""
    for line in block.splitlines():
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip())
        first = line.split()[0]
        if indent < 20:  # a new entry (continuations are indented to the description column)
            folders = [(i, f) for i, f in folders if i < indent]
            if first.endswith("/"):
                folders.append((indent, first))
            base = "".join(f for _, f in folders)
        names.update(base + w for w in re.findall(r"[\w.]+\.(?:py|dbc|tcss)\b", line))
    return names


def tree_modules() -> set[str]:
    return {str(p.relative_to(ROOT)) for pkg in PACKAGES for p in (ROOT / pkg).rglob("*")
            if p.suffix in (".py", ".dbc", ".tcss") and p.name != "__init__.py"}


def test_every_module_is_in_the_readme_layout():
    missing = sorted(tree_modules() - named_modules(layout_block()))
    assert not missing, f"not in the README's layout: {missing}"


def test_the_readme_layout_names_nothing_that_is_gone():
    gone = sorted(n for n in named_modules(layout_block()) if not (ROOT / n).exists())
    assert not gone, f"the README's layout names files that do not exist: {gone}"
