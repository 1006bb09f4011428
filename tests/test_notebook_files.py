"""Every file a notebook reads from the repository exists in it: a notebook run on a fresh clone
shows the shipped results, never a fallback for a file that is not there."""

import ast
import json
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def repository_paths(notebook: Path) -> list[str]:
    """The repository files and folders a notebook's code names: every ``Path("../X")``
    literal, and ``NAME / "file"`` where ``NAME = Path("../X")`` in the same notebook."""
    cells = json.loads(notebook.read_text())["cells"]
    code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
    tree = ast.parse(
        "\n".join(line for line in code.splitlines() if not line.startswith(("%", "!")))
    )
    roots, out = {}, []

    def literal(node):
        if (
            isinstance(node, ast.Call)
            and getattr(node.func, "id", None) == "Path"
            and len(node.args) == 1
            and isinstance(node.args[0], ast.Constant)
            and str(node.args[0].value).startswith("../")
        ):
            return node.args[0].value
        return None

    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and len(node.targets) == 1:
            target = getattr(node.targets[0], "id", None)
            if target and literal(node.value):
                roots[target] = literal(node.value)
    for node in ast.walk(tree):
        if (p := literal(node)) is not None:
            out.append(p)
        if (
            isinstance(node, ast.BinOp)
            and isinstance(node.op, ast.Div)
            and getattr(node.left, "id", None) in roots
            and isinstance(node.right, ast.Constant)
        ):
            out.append(f"{roots[node.left.id]}/{node.right.value}")
    return sorted(set(out))


@pytest.mark.parametrize("notebook", NOTEBOOKS, ids=lambda p: p.name)
def test_every_file_a_notebook_reads_is_in_the_repository(notebook):
    missing = [p for p in repository_paths(notebook) if not (notebook.parent / p).exists()]
    assert not missing, f"{notebook.name} reads {missing}, which the repository does not hold"


def test_the_path_finder_sees_literals_and_joined_names(tmp_path):
    nb = tmp_path / "x.ipynb"
    src = 'R = Path("../results")\nf = R / "summary.json"\ng = Path("../data/x.json")\n'
    nb.write_text(json.dumps({"cells": [{"cell_type": "code", "source": [src]}]}))
    assert repository_paths(nb) == ["../data/x.json", "../results", "../results/summary.json"]
