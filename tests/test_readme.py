"""The README's Python examples run as written (from the repository root, with ../shared beside it)."""

import os
import re

from conftest import REPO


def test_readme_python_blocks_run(shared, tmp_path, monkeypatch):
    text = (REPO / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert len(blocks) >= 2
    # The examples use ../shared relative to the repository; run them from a copy of that layout.
    root = tmp_path / "repo"
    root.mkdir()
    os.symlink(shared, tmp_path / "shared")
    os.symlink(REPO / "examples", root / "examples")
    monkeypatch.chdir(root)
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {})
    assert (root / "overlay.png").stat().st_size > 0
