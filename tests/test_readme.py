"""The README's Python example runs (so it cannot rot) and its commands are what CI runs."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def _block(marker: str) -> str:
    text = README.read_text()
    match = re.search(rf"<!-- {marker} -->\n```\w*\n(.*?)```", text, re.S)
    assert match, f"README lacks the {marker} block"
    return match.group(1)


def test_the_composition_example_runs(capsys):
    exec(compile(_block("example:compose"), "README.md:example:compose", "exec"), {})
    out = capsys.readouterr().out
    assert re.search(r"imagined return -?\d+\.\d+, KL \d\.\d{4}", out), out


def test_ci_reads_the_two_commands_from_the_readme():
    script = (README.parent / ".ci" / "run").read_text()
    assert "block ci:main" in script and "block ci:test" in script
    assert "pytest" in _block("ci:test") and "olbo train" in _block("ci:main")
    # .ci/run's own parser agrees with the one here
    out = subprocess.run(
        ["bash", "-c", f"source <(sed -n '/^block()/,/^}}/p' {README.parent / '.ci' / 'run'}); cd {README.parent}; block ci:test"],
        capture_output=True, text=True,
    ).stdout
    assert out.strip() == _block("ci:test").strip()
