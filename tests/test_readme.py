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


def _commands() -> list[str]:
    """Every shell command the README shows outside the two CI blocks: the lines of its ``bash`` blocks
    (continuations joined) and the inline ``olbo ...``, ``python -m ...`` and ``pip install ...`` spans."""
    text = README.read_text()
    ci = {_block("ci:main").strip(), _block("ci:test").strip()}
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        if block.strip() in ci:
            continue
        commands += [c.strip() for c in block.replace("\\\n", " ").splitlines() if c.strip() and not c.startswith("#")]
    commands += re.findall(r"`((?:olbo|python -m|pip install) [^`]+)`", text)
    return commands


def _check(command: str, tmp_path: Path) -> None:
    """Runs what is cheap to run, parses the rest with the program's own parser (and builds the config a
    train command would train), so an option the README names that the code lacks fails here."""
    import shlex
    import tomllib

    from olbo_jax import cli
    from olbo_jax import config as cfg

    words = [w for w in shlex.split(command) if "=" not in w or w.startswith("-")]  # drop VAR=value prefixes
    if words[:2] == ["pip", "install"]:
        extras = tomllib.loads((README.parent / "pyproject.toml").read_text())["project"]["optional-dependencies"]
        for spec in words[2:]:
            named = re.fullmatch(r"\.(?:\[([\w,-]+)\])?", spec)
            assert named, command
            assert set(filter(None, (named.group(1) or "").split(","))) <= set(extras), command
        return
    if words[0] == "olbo":
        try:
            args = cli._build_parser().parse_args(words[1:])
        except SystemExit as done:  # --help
            assert done.code == 0, command
            return
        if args.command == "train":
            overrides = {f: getattr(args, f) for f in cfg.Config.__dataclass_fields__ if f not in cli._EXPLICIT}
            cfg.make_config(args.env, args.algo, args.preset, seeds=args.seeds, stages=args.stages, **overrides)
        return
    assert words[:2] == ["python", "-m"], f"a README command no test checks: {command}"
    module = words[2]
    if module == "experiments.figures" and words[3] == "report":  # the committed results, into tmp_path
        from experiments import figures

        i = words.index("--results")
        assert figures.main([*words[3:i], "--results", str(tmp_path), *words[i + 2:]]) == 0
        for name in ("claims.md", "table.md"):
            assert (tmp_path / name).read_text() == (README.parent / words[i + 1] / name).read_text(), name
        return
    if module == "olbo_jax":
        return _check(shlex.join(["olbo", *words[3:]]), tmp_path) if words[3:] else None
    # the module's own parser, in this process (a process per module cost seconds of imports each)
    import contextlib
    import importlib
    import io

    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            importlib.import_module(module).main(["--help"])
    except SystemExit as done:  # argparse's --help
        assert done.code in (0, None), (command, done.code)
    else:
        raise AssertionError(f"{module} --help did not stop at its help")
    for option in (w for w in words[3:] if w.startswith("--")):
        assert option in out.getvalue(), (command, option)


def test_every_command_the_readme_shows_is_one_the_code_takes(tmp_path, monkeypatch):
    import sys

    monkeypatch.chdir(README.parent)  # the commands' paths are the repository's

    if str(README.parent) not in sys.path:  # `experiments` and `benchmarks` are top-level folders
        sys.path.insert(0, str(README.parent))
    commands = _commands()
    assert any(c.startswith("olbo train") for c in commands) and any("report" in c for c in commands)
    for i, command in enumerate(commands):
        _check(command, tmp_path / str(i))
