"""Hub-style checkpoints: save_pretrained / from_pretrained act identically, the card parses
with the Hub's own metadata reader and states the numbers it is given, tampering is refused."""

import json

import numpy as np
import pytest
import torch
from huggingface_hub.repocard import metadata_load

from dwamlib.fr3 import HOME_Q
from dwamlib.model.card import deviations, results_table
from dwamlib.model.checkpoint import CheckpointError
from dwamlib.model.config import ModelConfig
from dwamlib.policy import InferenceConfig, Policy

SUMMARY = {
    "successes": 150,
    "trials": 240,
    "sr": 62.5,
    "sr_ci95": [56.22, 68.38],
    "ms": 71.04,
    "levels": {
        "1": {"successes": 70, "trials": 80, "sr": 87.5, "sr_ci95": [78.5, 93.1], "ms": 90.0},
        "3": {"successes": 30, "trials": 80, "sr": 37.5, "sr_ci95": [27.7, 48.5], "ms": 50.2},
    },
}


def _chunk(policy, seed=3):
    rng = np.random.default_rng(seed)
    h, w = policy.image_size
    images = {c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in policy.cameras}
    hist = policy.new_history()
    for t in range(3):
        hist.push(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), 0.05 * t)
    return policy.query(
        images,
        np.r_[HOME_Q, 1.0].astype(np.float32),
        hist.observation(),
        "grasp the moving toy car",
        generator=torch.Generator().manual_seed(seed),
    )


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    policy = Policy.untrained(ModelConfig.tiny(variant="full"), seed=1)
    policy.with_inference(InferenceConfig(hold_start=0.4, action_noise_scale=0.5))
    folder = tmp_path_factory.mktemp("hub") / "full"
    recipe = {"name": "competent", "stage3": {"steps": 9000}}
    results = {"protocol": "240 trials on the test seeds", "summary": SUMMARY}
    policy.save_pretrained(folder, recipe=recipe, results=results)
    return policy, folder


def test_a_saved_policy_loads_and_acts_identically(saved):
    policy, folder = saved
    names = {p.name for p in folder.iterdir()}
    assert {"weights.safetensors", "meta.json", "config.json", "README.md"} <= names
    loaded = Policy.from_pretrained(folder)
    np.testing.assert_array_equal(_chunk(loaded), _chunk(policy))
    assert loaded.inference == policy.inference  # it acts as it was measured
    config = json.loads((folder / "config.json").read_text())
    assert config["variant"] == "full" and config["chunk_size"] == policy.cfg.chunk
    assert config["inference"]["action_noise_scale"] == 0.5


def test_the_card_parses_with_the_hubs_reader_and_states_the_numbers(saved):
    policy, folder = saved
    meta = metadata_load(folder / "README.md")
    assert meta["library_name"] == "dwamlib" and meta["pipeline_tag"] == "robotics"
    assert "dynamicwam" in meta["tags"]
    card = (folder / "README.md").read_text()
    assert "| **overall** | 240 | 62.5 [56.2, 68.4] | 71.0 |" in card
    assert "| Level 3 | 80 | 37.5 [27.7, 48.5] | 50.2 |" in card
    assert results_table(SUMMARY) in card and '"steps": 9000' in card
    assert "240 trials on the test seeds" in card
    for d in deviations(policy.cfg):
        assert d in card
    assert any("video_dim 192 (paper 2048)" in d for d in deviations(policy.cfg))


def test_a_config_of_another_checkpoint_is_refused(saved, tmp_path):
    _, folder = saved
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    config = json.loads((copy / "config.json").read_text())
    config["checkpoint_id"] = "0" * 16
    (copy / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="describes checkpoint"):
        Policy.from_pretrained(copy)
    (copy / "config.json").unlink()  # a plain checkpoint folder loads
    assert Policy.from_pretrained(copy).cfg.variant == "full"
    data = bytearray((copy / "weights.safetensors").read_bytes())
    data[-1] ^= 1
    (copy / "weights.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="damaged"):
        Policy.from_pretrained(copy)


def test_a_name_that_is_neither_folder_nor_hub_id_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="neither a folder"):
        Policy.from_pretrained(tmp_path / "no" / "such" / "policy")
