"""The episode starts a collection records: a held start watches before it intercepts; the
retired collection levers are refused by name."""

import json

import numpy as np
import pytest

from dwamlib.dataset import CollectConfig, DemoDataset
from dwamlib.dataset.collect import collect_config_of
from dwamlib.model.config import LEVER_COMMIT
from dwamlib.motion import MotionConfig


def test_a_dataset_of_a_retired_collection_lever_names_its_commit(tmp_path):
    """Start jitter and recovery demonstrations left with the lever study (docs/levers.md): a
    manifest that used one, or an episode entry that is a recovery demonstration or a
    relabelled rollout, is refused with the commit that still reads it; at their neutral
    values nothing changes."""
    manifest = {"cameras": ["head"], "image_size": [32, 32], "hold_start": 0.4}
    assert collect_config_of(manifest) == CollectConfig((32, 32), ("head",), hold_start=0.4)
    for lever in ({"miss_first": 0.05}, {"start_jitter": 0.15}):
        with pytest.raises(ValueError, match=f"retired lever .*{LEVER_COMMIT}"):
            collect_config_of({**manifest, **lever})
    assert collect_config_of({**manifest, "start_jitter": 0.0}).hold_start == 0.4
    entry = dict(name="line_cube_000000", task="line_cube", split="train", success=True, steps=9)
    for old in ({"train_from": 4}, {"relabelled": True}):
        (tmp_path / "manifest.json").write_text(
            json.dumps(
                {
                    "motion": MotionConfig().to_dict(),
                    "flow_camera": "head",
                    "episodes": [{**entry, **old}],
                }
            )
        )
        with pytest.raises(ValueError, match=f"retired levers .*{LEVER_COMMIT}"):
            DemoDataset(tmp_path, split="all")


def test_a_held_start_demonstration_watches_then_intercepts():
    from dwamlib.dataset.collect import record_episode

    ep = record_episode("line_cube", 3, CollectConfig(cameras=("head",), hold_start=0.4))
    assert ep.meta["success"]
    # 8 steps holding the start pose, gripper open, while the target moves on
    np.testing.assert_allclose(ep.action[:8], np.r_[ep.state[0, :7], 1.0][None].repeat(8, 0))
    np.testing.assert_allclose(ep.state[7, :7], ep.state[0, :7], atol=2e-3)
    assert np.linalg.norm(ep.privileged[8, :2] - ep.privileged[0, :2]) > 0.01
    assert np.abs(ep.action[8, :7] - ep.action[0, :7]).max() > 1e-3  # then the expert moves
    with pytest.raises(ValueError, match="hold_start"):
        record_episode("line_cube", 3, CollectConfig(cameras=("head",), hold_start=-1.0))
