"""The viser viewer serves the scene on localhost and moves it with the simulator."""

import socket
import urllib.request

import numpy as np

from dwamlib.sim import make_env
from dwamlib.sim.robot import HOME_Q
from dwamlib.viz.viewer import SimViewer


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_viewer_serves_the_scene_and_follows_the_env():
    env = make_env("tt_cube", cameras=())
    env.reset(0)
    viewer = SimViewer(env.model, port=_free_port())
    try:
        names = viewer.node_names()
        assert "/world/target/target_geom" in names
        assert "/cameras/head" in names and "/cameras/side" in names
        assert any(n.startswith("/world/fr3_link7/") for n in names)
        assert any(n.startswith("/world/hand_left_finger/") for n in names)
        page = urllib.request.urlopen(viewer.url, timeout=20).read()
        assert b"<html" in page.lower()
        viewer.follow(env)
        node = viewer.nodes[env.model.geom("target_geom").id]
        before = np.array(node.position)
        for _ in range(10):
            env.step(np.r_[HOME_Q, 1.0])
        viewer.follow(env)
        after = np.array(node.position)
        np.testing.assert_allclose(after, env.data.geom_xpos[env.model.geom("target_geom").id])
        assert np.linalg.norm(after - before) > 0.005
    finally:
        viewer.stop()
