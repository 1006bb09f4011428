"""A user with a real arm needs the runtime, not the simulator: ``import dwamlib.deploy`` (and a
policy) work with ``mujoco`` impossible to import, and ``dwamlib.deploy`` never imports
``dwamlib.sim`` or ``dwamlib.eval``."""

import subprocess
import sys
import textwrap


def test_deploy_imports_without_mujoco():
    code = textwrap.dedent(
        """
        import sys

        class Block:
            def find_spec(self, name, path=None, target=None):
                if name == "mujoco" or name.startswith("mujoco."):
                    raise ImportError("mujoco is blocked in this test")
                return None

        sys.meta_path.insert(0, Block())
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
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr[-3000:]
