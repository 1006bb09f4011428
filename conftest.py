"""Repository-wide pytest setup: quick mode for notebooks, headless MuJoCo, one BLAS thread each.

These are set before any notebook kernel starts, so nbmake's kernels inherit them.
"""

import os

os.environ.setdefault("DWAM_QUICK", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
_menagerie = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "shared", "menagerie")
if "MENAGERIE_ROOT" not in os.environ and os.path.isdir(_menagerie):
    os.environ["MENAGERIE_ROOT"] = os.path.abspath(_menagerie)
