"""A user with a real arm needs the runtime, not the simulator: ``import dwamlib.deploy`` (and a
policy) work with ``mujoco`` impossible to import, and ``dwamlib.deploy`` never imports
``dwamlib.sim`` or ``dwamlib.eval``."""

import subprocess
import sys
import textwrap

_BLOCK = """
import sys

class Block:
    def find_spec(self, name, path=None, target=None):
        if name == "mujoco" or name.startswith("mujoco."):
            raise ImportError("mujoco is blocked in this test")
        return None

sys.meta_path.insert(0, Block())
"""


def run_without_mujoco(code: str) -> None:
    """Run ``code`` in a fresh interpreter where ``import mujoco`` fails; it must print ok."""
    res = subprocess.run(
        [sys.executable, "-c", _BLOCK + textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr[-3000:]


def test_deploy_imports_without_mujoco():
    run_without_mujoco(
        """
        import numpy as np

        import dwamlib.deploy
        from dwamlib.deploy import ChunkExecutor, RealCore, Robot, SafetyLayer
        from dwamlib.policy import Policy

        from dwamlib.fr3 import HOME_Q

        safety = SafetyLayer()
        q, g = safety.filter(np.r_[HOME_Q + 5.0, 0.5], HOME_Q)  # far beyond the limits
        assert np.all(q <= safety.q_max) and safety.clipped_position == 7 and g == 0.5
        Policy.untrained(seed=0)
        loaded = sorted(m for m in sys.modules if m.startswith(("dwamlib.sim", "dwamlib.eval")))
        assert not loaded, loaded
        assert "mujoco" not in sys.modules
        print("ok")
        """
    )


def test_cli_parser_builds_without_mujoco():
    """``python -m dwamlib --help`` and the parsing of every command need neither MuJoCo nor the
    evaluation: the choices come from ``dwamlib.choices``."""
    run_without_mujoco(
        """
        from dwamlib.__main__ import _parser

        p = _parser()
        a = p.parse_args(["collect", "--out", "x", "--visual-shift", "randomised"])
        assert a.visual_shift == "randomised"
        assert p.parse_args(["experiment", "sweep", "--runs", "r", "--out", "o"]).name == "sweep"
        loaded = sorted(m for m in sys.modules if m.startswith(("dwamlib.sim", "dwamlib.eval")))
        assert not loaded, loaded
        assert "mujoco" not in sys.modules
        print("ok")
        """
    )
