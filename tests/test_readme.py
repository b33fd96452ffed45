"""README.md's tour and Python example, read from README.md itself so they cannot drift.

Fast (default run): every `dentdb` command line of the tour parses with the real command line
(commands, options, choices and required arguments exist as written), and every name the Python
example takes from dentdb and shapemodel exists. Slow (``-m slow``): the tour runs as written, top to
bottom, in an empty folder, then the Python example runs as a plain script there.
"""
from __future__ import annotations

import ast
import importlib
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import click
import pytest

from dentdb.cli import cli

README = Path(__file__).resolve().parents[1] / "README.md"


def block(heading: str, language: str) -> str:
    """The first ```language block after the line ``heading``."""
    text = README.read_text(encoding="utf-8")
    start = text.index(f"\n{heading}\n")
    match = re.compile(rf"```{language}\n(.*?)```", re.S).search(text, start)
    assert match, f"no {language} block after {heading!r} in README.md"
    return match.group(1)


def tour_commands() -> list[list[str]]:
    """The tour's dentdb invocations as argument lists (a $(...) substitution's inner command
    included; shell variables stand for a record id)."""
    script = block("## A tour of the command line", "sh").replace("\\\n", " ")
    commands = []
    for line in script.splitlines():
        inner = re.search(r"\$\((dentdb [^|)]*)", line)
        text = inner.group(1) if inner else line
        words = shlex.split(text, comments=True)
        if words and words[0] == "dentdb":
            commands.append(["0123abcd" if w.startswith("$") else w for w in words[1:]])
    return commands


def test_tour_covers_the_workflow():
    names = {words[0] for words in tour_commands()}
    assert {"phantom", "ingest", "query", "info", "render", "export", "segment", "align",
            "correspond", "heightmaps", "prior", "fea", "share", "verify"} <= names


@pytest.mark.parametrize("words", tour_commands(), ids=lambda w: " ".join(w[:2]))
def test_tour_command_parses_as_written(words, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for folder in ("scans", "teeth.db", "out"):
        (tmp_path / folder).mkdir()
    for name in ("scans/manifest.csv", "molars.zip", "molar.feb", "crowns.prior.h5",
                 "molars.prior.h5"):
        (tmp_path / name).write_text("")
    context = cli.make_context("dentdb", list(words), resilient_parsing=True)
    command, args = cli, list(words)
    while isinstance(command, click.Group):  # down to the command the line names
        name, args = args[0], args[1:]
        command = command.get_command(context, name)
        assert command is not None, f"dentdb has no command {name!r}: {' '.join(words)}"
        if isinstance(command, click.Group):
            context = command.make_context(name, list(args), parent=context, resilient_parsing=True)
    command.make_context(name, args, parent=context)  # raises UsageError on anything unknown


def test_python_example_names_exist():
    source = block("## The Python API", "python")
    tree = ast.parse(source)  # it is valid Python
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                and node.value.id in ("dentdb", "shapemodel"):
            assert hasattr(importlib.import_module(node.value.id), node.attr), node.attr
        if isinstance(node, ast.ImportFrom):
            module = importlib.import_module(node.module)
            for alias in node.names:
                assert hasattr(module, alias.name), f"{node.module}.{alias.name}"


@pytest.mark.slow
def test_tour_and_python_example_run_as_written(tmp_path):
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    tour = subprocess.run(["bash", "-euo", "pipefail", "-c",
                           block("## A tour of the command line", "sh")],
                          cwd=tmp_path, env=env, capture_output=True, text=True)
    assert tour.returncode == 0, tour.stderr[-3000:]
    (tmp_path / "example.py").write_text(block("## The Python API", "python"))
    example = subprocess.run([sys.executable, "example.py"], cwd=tmp_path, env=env,
                             capture_output=True, text=True)
    assert example.returncode == 0, example.stderr[-3000:]
    assert "stored" in example.stdout
