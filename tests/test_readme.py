"""The README stays true: its Python snippets run, and its Quickstart test
command is the one that .ci/run executes."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_python_snippets_run():
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks
    exec(compile("\n".join(blocks), "README.md", "exec"), {})


def test_quickstart_has_two_commands_and_ci_runs_the_test_one():
    text = (ROOT / "README.md").read_text()
    quick = text.split("## Quickstart", 1)[1].split("```bash", 1)[1].split("```", 1)[0].strip().splitlines()
    assert len(quick) == 2
    assert quick[1].startswith("python -m pip install") and "pytest" in quick[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert "grep -m1 -E '^python -m pip install .*&& python -m pytest' README.md" in ci
