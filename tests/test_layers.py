"""The package's layers (docs/design.md, "Layers"): a module imports its own layer and the layers
below it, never one above, and no modules import each other in a circle, counting the imports
inside functions too."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "dwamlib"
# low to high; a module belongs to the longest prefix that names it
LAYERS = (
    ("dwamlib", "dwamlib.utils", "dwamlib.choices", "dwamlib.fr3"),
    ("dwamlib.motion",),
    ("dwamlib.model",),
    ("dwamlib.rtc",),
    ("dwamlib.policy",),
    ("dwamlib.deploy",),
    ("dwamlib.sim",),
    ("dwamlib.dataset",),
    ("dwamlib.viz",),
    ("dwamlib.train",),
    ("dwamlib.baselines",),
    ("dwamlib.rollout",),
    ("dwamlib.recipe",),
    ("dwamlib.eval",),
    ("dwamlib.bench", "dwamlib.demo", "dwamlib.__main__"),
)


def _modules() -> dict[str, Path]:
    out = {}
    for f in PACKAGE.rglob("*.py"):
        parts = f.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


MODULES = _modules()


def layer_of(module: str) -> int:
    best, layer = -1, None
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, layer = len(p), i
    if layer is None:
        raise AssertionError(f"{module} is in no layer: add it to LAYERS and docs/design.md")
    return layer


def imports_of(path: Path) -> set[str]:
    """The package's modules that ``path`` imports anywhere in it (``from dwamlib import x``
    counts as ``dwamlib.x`` where x is a module)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            base = node.module
            if not base.startswith("dwamlib"):
                continue
            subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in MODULES]
            out.update(subs if subs else [base])
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] == "dwamlib")
    return out


def graph() -> dict[str, set[str]]:
    return {m: {t for t in imports_of(f) if t in MODULES and t != m} for m, f in MODULES.items()}


def test_every_module_has_a_layer():
    for m in MODULES:
        layer_of(m)


def test_no_module_imports_a_higher_layer():
    upward = [
        f"{m} (layer {layer_of(m)}) imports {t} (layer {layer_of(t)})"
        for m, targets in graph().items()
        for t in sorted(targets)
        if layer_of(t) > layer_of(m)
    ]
    assert not upward, "\n".join(upward)


def circles(g: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in g:
        if v not in index:
            visit(v)
    return out


def test_no_import_circle():
    assert circles(graph()) == []


@pytest.mark.parametrize(
    "g, expected",
    [
        ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
        ({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}, [["a", "b", "c"]]),
    ],
)
def test_the_circle_finder_finds_circles(g, expected):
    assert circles(g) == expected
