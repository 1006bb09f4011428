"""dwamlib: a notebook-first workbench that reimplements DynamicWAM.

DynamicWAM is a world-action model for manipulating moving targets. Its motion representation has
two paths: a history of rendered optical-flow frames encoded with the current image by a frozen
video VAE (where motion is), and 12-D kinematic descriptors turned into tokens for the action
expert (how far and how fast). See ``README.md`` for the package map and the notebooks.
"""

from __future__ import annotations

import os

__version__ = "0.1.0"


def quick_mode() -> bool:
    """True when ``DWAM_QUICK`` asks every notebook and end-to-end command to shrink for CI.

    Any value other than empty, ``0``, ``false`` or ``no`` switches quick mode on.
    """
    return os.environ.get("DWAM_QUICK", "").strip().lower() not in ("", "0", "false", "no")


__all__ = ["__version__", "quick_mode"]
