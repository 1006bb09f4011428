"""The recipe scripts (``scripts/recipe_*.sh``) call ``scripts/lever.py`` and ``python -m
dwamlib`` with the arguments their command lines accept: each recipe runs under ``sh`` with a
``python`` on the PATH that records its arguments instead of running, and every recorded call
is parsed by the parser it names. A renamed or dropped flag fails here, not two hours into a
recipe."""

import os
import re
import stat
import subprocess
from pathlib import Path

import pytest

from dwamlib.__main__ import _parser as dwamlib_parser
from tests.scripts import lever_script

ROOT = Path(__file__).resolve().parents[1]
RECIPES = sorted((ROOT / "scripts").glob("recipe_*.sh"))
FAKE_PYTHON = """#!/bin/sh
for a in "$@"; do printf '%s\\037' "$a" >> "$CALLS"; done
printf '\\n' >> "$CALLS"
"""


def first_choice(script: Path) -> list[str]:
    """The first choice of a recipe's usage line (``${1:?usage: sh X.sh a|b|c}``), or none."""
    m = re.search(r"\$\{1:\?usage: sh \S+ ([^|}\s]+)", script.read_text())
    return [m.group(1)] if m else []


def recorded_calls(script: Path, tmp_path: Path) -> list[list[str]]:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fake = bin_dir / "python"
    fake.write_text(FAKE_PYTHON)
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    calls = tmp_path / "calls"
    env = {
        **os.environ,
        "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
        "CALLS": str(calls),
        "RUNS": str(tmp_path / "runs"),  # nothing there: every guarded step is called
    }
    subprocess.run(
        ["sh", str(script), *first_choice(script)], cwd=ROOT, env=env, check=True, timeout=60
    )
    lines = calls.read_text().splitlines() if calls.exists() else []
    return [line.split("\x1f")[:-1] for line in lines]


def refused(script: Path, calls: list[list[str]]) -> list[str]:
    """The recorded calls that the command line they name refuses (argparse exits on an unknown
    flag or a missing value); a call to python that is neither lever.py nor dwamlib fails."""
    lever = lever_script().parser()
    dwamlib = dwamlib_parser()
    out = []
    for call in calls:
        if call[:1] == ["scripts/lever.py"]:
            parse, argv = lever.parse_args, call[1:]
        elif call[:2] == ["-m", "dwamlib"]:
            parse, argv = dwamlib.parse_args, call[2:]
        else:
            raise AssertionError(f"{script.name} calls python with {call}: not a known command")
        try:
            parse(argv)
        except SystemExit:
            out.append(" ".join(call))
    return out


def test_the_recipes_are_found():
    assert {"recipe_l18.sh", "recipe_l30.sh", "recipe_variant.sh"} <= {r.name for r in RECIPES}


@pytest.mark.parametrize("script", RECIPES, ids=[r.name for r in RECIPES])
def test_a_recipe_calls_its_commands_with_arguments_they_accept(script, tmp_path):
    calls = recorded_calls(script, tmp_path)
    assert calls, f"{script.name} called nothing"
    assert any(c[:1] == ["scripts/lever.py"] for c in calls), f"{script.name} never calls lever.py"
    assert refused(script, calls) == [], f"{script.name}: these calls are refused"


def test_a_flag_the_parser_does_not_know_is_caught(tmp_path):
    """The check itself can fail: of a recipe's two calls, the one with a misspelt flag is
    refused, the right one is not."""
    bad = tmp_path / "recipe_bad.sh"
    bad.write_text(
        "python scripts/lever.py eval --policy a=b --out x --trials 20\n"
        "python scripts/lever.py eval --policy a=b --out x --trails 20\n"
    )
    calls = recorded_calls(bad, tmp_path)
    assert refused(bad, calls) == ["scripts/lever.py eval --policy a=b --out x --trails 20"]
