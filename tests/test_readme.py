"""The README a newcomer reads: short, its links inside the repository, its Python example
working from any directory."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def test_the_readme_is_short_and_its_docs_pages_exist():
    text = README.read_text()
    assert len(text.encode()) <= 12 * 1024
    pages = set(re.findall(r"`(docs/[\w./-]+)`", text))
    assert {"docs/physics.md", "docs/scenes.md", "docs/campaigns.md", "docs/analysis.md",
            "docs/schema.md", "docs/performance.md", "docs/reproduction.md",
            "docs/protocol.md", "docs/sensitivity.md"} <= pages
    missing = [page for page in sorted(pages) if not (ROOT / page).is_file()]
    assert missing == []
    # Nothing that points outside the repository (tests/test_docs.py checks the paths in it).
    assert "http" not in text


def test_the_readme_commands_name_files_that_exist():
    text = README.read_text()
    for path in re.findall(r"\b((?:scenes|sweeps)/[\w.-]+\.toml)\b", text):
        assert (ROOT / path).is_file(), path


def test_the_readme_python_example_runs_from_any_directory(tmp_path):
    text = README.read_text()
    (code,) = re.findall(r"```python\n(.*?)```", text, re.S)
    script = tmp_path / "example.py"
    script.write_text(code)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    e, z = (float(v) for v in proc.stdout.split())
    assert 0.3 < e < 20 and 0 <= z < 14
    assert sorted(p.name for p in tmp_path.iterdir()) == ["example.py"]  # it writes nothing
