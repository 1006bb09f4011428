"""The LeRobot-shaped interface: LeRobot's keys and image convention, the synchronous protocol
of select_action, real-time chunking through predict_action_chunk, and refusals by name."""

import numpy as np
import pytest
import torch

from dwamlib.deploy import LeRobotInterface
from dwamlib.deploy.lerobot import image_from_lerobot
from dwamlib.fr3 import HOME_Q
from dwamlib.rtc import RTCConfig, make_prefix


def _obs(rng, policy, task="grasp the moving toy car"):
    h, w = policy.image_size
    frames = {c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in policy.cameras}
    obs = {
        f"observation.images.{c}": torch.from_numpy(f).permute(2, 0, 1).float()[None] / 255.0
        for c, f in frames.items()
    }
    obs["observation.state"] = torch.from_numpy(np.r_[HOME_Q, 1.0].astype(np.float32))[None]
    obs["task"] = [task]
    return obs, frames


def test_lerobot_images_come_back_bit_for_bit():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    chw = torch.from_numpy(frame).permute(2, 0, 1).float() / 255.0
    np.testing.assert_array_equal(image_from_lerobot(chw[None], "img"), frame)
    np.testing.assert_array_equal(image_from_lerobot(chw.numpy(), "img"), frame)
    np.testing.assert_array_equal(image_from_lerobot(frame, "img"), frame)
    with pytest.raises(ValueError, match="channel first"):
        image_from_lerobot(chw.permute(1, 2, 0), "img")
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        image_from_lerobot(chw * 255.0, "img")
    with pytest.raises(ValueError, match="batch of 2"):
        image_from_lerobot(torch.stack([chw, chw]), "img")


def test_select_action_holds_then_executes_whole_chunks(policy):
    """The start hold (gripper open), then one query per chunk: the actions are the chunk's,
    in order, and the next query comes when the queue is empty."""
    held = policy.with_hold_start(0.1)  # 2 ticks at 20 Hz
    query = held.query
    try:
        agent = LeRobotInterface(held)
        calls = []
        held.query = lambda *a, **k: calls.append(1) or query(*a, **k)
        rng = np.random.default_rng(1)
        agent.reset(seed=4)
        actions = [agent.select_action(_obs(rng, held)[0])[0].numpy() for _ in range(2 + 32)]
    finally:
        held.with_hold_start(0.0)
        del held.query
    for a in actions[:2]:
        np.testing.assert_array_equal(a, np.r_[HOME_Q.astype(np.float32), 1.0])
    assert len(calls) == 2 and len(agent.queue) == 0 and held.cfg.chunk == 16
    assert actions[2].shape == (8,) and not np.allclose(actions[2], actions[3])


def test_predict_action_chunk_is_the_policys_query(policy):
    """Same observation, same sampler seed: the chunk of ``Policy.query``; with the old plan
    and a delay, the guided chunk of ``make_prefix`` (real-time chunking)."""
    rng = np.random.default_rng(2)
    obs, frames = _obs(rng, policy)
    agent = LeRobotInterface(policy)
    agent.reset(seed=7)
    chunk = agent.predict_action_chunk(obs)
    assert chunk.shape == (1, policy.cfg.chunk, 8) and chunk.dtype == torch.float64
    hist = policy.new_history()
    hist.push(frames[policy.camera], 0.0)
    direct = policy.query(
        frames,
        np.r_[HOME_Q, 1.0].astype(np.float32),
        hist.observation(),
        obs["task"][0],
        generator=torch.Generator().manual_seed(7),
    )
    np.testing.assert_array_equal(chunk[0].numpy(), direct)

    old = chunk[0].numpy()[3:]  # the plan left from the last chunk
    obs2, frames2 = _obs(rng, policy)
    g = torch.Generator().manual_seed(11)
    agent.generator = torch.Generator().manual_seed(11)
    guided = agent.predict_action_chunk(obs2, inference_delay=2, prev_chunk_left_over=old[None])
    hist.push(frames2[policy.camera], 0.05)
    rtc = RTCConfig.for_execution("rtc", horizon=policy.cfg.chunk)
    expected = policy.query(
        frames2,
        np.r_[HOME_Q, 1.0].astype(np.float32),
        hist.observation(),
        obs["task"][0],
        prefix=make_prefix(old, 2, rtc, "guided"),
        generator=g,
    )
    np.testing.assert_array_equal(guided[0].numpy(), expected)
    with pytest.raises(ValueError, match="inference_delay"):
        agent.predict_action_chunk(obs2, prev_chunk_left_over=old)


def test_bad_observations_are_refused_by_name(policy):
    agent = LeRobotInterface(policy)
    obs, _ = _obs(np.random.default_rng(3), policy)
    for key in ("observation.state", "task", f"observation.images.{policy.camera}"):
        with pytest.raises(KeyError, match=key.replace(".", r"\.")):
            agent.select_action({k: v for k, v in obs.items() if k != key})
    with pytest.raises(ValueError, match="8 values"):
        agent.select_action({**obs, "observation.state": torch.zeros(1, 7)})
    with pytest.raises(ValueError, match="one task"):
        agent.select_action({**obs, "task": ["a", "b"]})
    with pytest.raises(TypeError, match="dict"):
        agent.select_action([obs])
    assert agent.input_features[-2:] == ("observation.state", "task")
