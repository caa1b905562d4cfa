"""The README's Python examples run as written."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_examples_run() -> None:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert len(blocks) >= 2
    namespace: dict[str, object] = {}
    for block in blocks:  # later blocks use names of earlier ones, as a reader would
        exec(compile(block, str(README), "exec"), namespace)
    assert namespace["walls"] and len(namespace["walls"]) == 6  # type: ignore[arg-type]
    assert abs(namespace["r"].inlier_ratio - 0.2) < 0.03  # type: ignore[attr-defined]
    assert namespace["result"].success  # type: ignore[attr-defined]


def test_readme_starts_with_the_two_commands() -> None:
    text = README.read_text()
    first = text.split("\n## ")[1]
    assert "make demo" in first and "make test" in first
