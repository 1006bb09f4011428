"""The deployment viewer in a real browser: headless Chromium loads the page and draws the scene."""

import shutil
import socket
import subprocess

import numpy as np
import pytest
from PIL import Image

from dwamlib.sim import make_env
from dwamlib.sim.robot import HOME_Q
from dwamlib.viz.viewer import SimViewer

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
GREEN = np.array([40, 200, 90])


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _green_pixels(img):
    return int((np.abs(img - GREEN).sum(-1) < 60).sum())


def _screenshot(url, shot, budget_ms):
    run = subprocess.run(
        [
            CHROMIUM,
            "--headless=new",
            "--no-sandbox",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--window-size=800,600",
            f"--virtual-time-budget={budget_ms}",
            f"--screenshot={shot}",
            url,
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert shot.exists(), run.stderr[-2000:]


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (.ci/run installs it)")
def test_headless_chromium_renders_the_scene_and_the_chunk(tmp_path):
    env = make_env("tt_cube", cameras=())
    env.reset(0)
    viewer = SimViewer(env.model, port=_free_port())
    clients = []
    viewer.server.on_client_connect(lambda c: clients.append(c))
    try:
        viewer.follow(env)
        chunk = np.tile(HOME_Q, (16, 1))
        chunk[:, 0] += np.linspace(0, 0.6, 16)  # sweep the base joint: a visible arc
        path = viewer.show_chunk(env.data.qpos.copy(), chunk, executed=4)
        viewer.show_status("**rtc** · queue 5 · idle ticks 0")
        viewer.show_flow(np.full((4, 32, 32, 3), 128, np.uint8))
        # the path is forward kinematics of the chunk: it starts at the gripper
        grip = env.data.site_xpos[env.model.site("grip").id]
        np.testing.assert_allclose(path[0], grip, atol=1e-6)
        assert np.linalg.norm(path[-1] - path[0]) > 0.1
        names = set(viewer.node_names())
        assert {"/world/target/target_geom", "/cameras/head"} <= names
        # Under a loaded machine the page can take a while to receive the scene: retake the
        # screenshot with a longer virtual-time budget until the chunk's path shows (or give up).
        for attempt, budget in enumerate((8000, 16000, 30000)):
            shot = tmp_path / f"viewer{attempt}.png"
            _screenshot(viewer.url, shot, budget)
            img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
            if _green_pixels(img) >= 5:
                break
    finally:
        viewer.stop()
        env.close()
    assert clients, "the page never opened the viewer's websocket"
    scene = img[180:, :450]  # left of the GUI panel, below the notifications
    not_white = (np.abs(scene - 255).sum(-1) > 30).mean()
    assert not_white > 0.2, f"the scene looks blank ({not_white:.1%} drawn)"
    assert _green_pixels(img) >= 5, "the predicted chunk's path is not drawn"
