"""The project's scripts as modules, for tests that call their functions directly."""

import importlib.util
from pathlib import Path


def lever_script():
    """``scripts/lever.py`` loaded as a module."""
    script = Path(__file__).resolve().parents[1] / "scripts" / "lever.py"
    spec = importlib.util.spec_from_file_location("lever_script", script)
    lever = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(lever)
    return lever
