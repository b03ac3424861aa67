"""Every Python example in README.md and docs/*.md runs as written (each block a program of its
own, in an empty temporary folder)."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _blocks():
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for i, code in enumerate(re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S)):
            yield pytest.param(code, id=f"{page.relative_to(ROOT)}-{i}")


EXAMPLES = list(_blocks())


def test_the_readme_has_python_examples():
    assert sum("README.md" in p.id for p in EXAMPLES) >= 2


@pytest.mark.parametrize("code", EXAMPLES)
def test_example_runs_as_written(code, tmp_path):
    (tmp_path / "example.py").write_text(code)
    r = subprocess.run([sys.executable, "example.py"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"{code}\n--- stderr ---\n{r.stderr[-4000:]}"
