"""The guides whose Python blocks are complete run as a user copies them: the ```python blocks
of the page, in order, concatenated into one file and run in a fresh interpreter
(docs/guides/custom_controller.md says so of itself)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COMPLETE = ["docs/guides/custom_controller.md"]  # pages whose blocks make one program
BLOCK = re.compile(r"^```python\n(.*?)^```$", re.M | re.S)


def python_blocks(text: str) -> list:
    """The bodies of the ```python blocks of a Markdown page, in order."""
    return BLOCK.findall(text)


def test_python_blocks_are_read_in_order():
    text = ("intro\n```python\na = 1\n```\n\n```text\nout\n```\n```bash\nls\n```\n"
            "```python\nb = a + 1\n\nprint(b)\n```\n")
    assert python_blocks(text) == ["a = 1\n", "b = a + 1\n\nprint(b)\n"]


@pytest.mark.slow
@pytest.mark.parametrize("page", COMPLETE)
def test_the_guides_code_runs_as_copied(page, tmp_path):
    blocks = python_blocks((ROOT / page).read_text())
    assert len(blocks) >= 10, f"{page}: expected its Python blocks, found {len(blocks)}"
    script = tmp_path / "guide.py"
    script.write_text("\n\n".join(blocks))
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                          text=True, timeout=1800)
    assert proc.returncode == 0, f"{page} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    assert "Traceback" not in proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("AdaptiveLaw ok") and lines[1].startswith("PDGravity   ok")
