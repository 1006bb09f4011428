"""``python -m dwamlib view``: the viewer following the scripted expert live, or a replay."""

from __future__ import annotations

import time

from dwamlib.dataset import load_episode
from dwamlib.sim import make_env
from dwamlib.sim.expert import ScriptedExpert
from dwamlib.viz.viewer import SimViewer


def serve(
    task: str,
    *,
    seed: int = 0,
    episode: str | None = None,
    port: int = 8080,
    seconds: float | None = None,
) -> None:
    if episode is not None:
        ep = load_episode(episode)
        task = ep.task
    env = make_env(task, cameras=())
    env.reset(ep.seed if episode is not None else seed)
    viewer = SimViewer(env.model, port=port)
    print(f"viewer at {viewer.url} (Ctrl-C to stop)")
    start = time.monotonic()
    try:
        while seconds is None or time.monotonic() - start < seconds:
            if episode is not None:
                viewer.replay(ep.qpos)
                continue
            expert = ScriptedExpert(env)
            env.reset(seed)
            expert.reset()
            while not env.done and (seconds is None or time.monotonic() - start < seconds):
                env.step(expert.act())
                viewer.follow(env)
                time.sleep(0.05)
            seed += 1
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
