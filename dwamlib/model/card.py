"""Checkpoints a Hub user recognises: ``config.json`` and a model card beside the weights.

``Policy.save_pretrained(folder)`` writes the dwamlib checkpoint (``weights.safetensors`` and the
hashed ``meta.json``, ``dwamlib.model.checkpoint``) and, beside it, ``config.json`` (the model's
architecture and inference settings in plain JSON, with the checkpoint's identity) and
``README.md``: a model card with the Hub's YAML metadata block (``library_name``, ``license``,
``pipeline_tag: robotics``, ``tags``), then what the policy is, its inputs and outputs, the recipe
that built it, the table it was measured with and how the build differs from the paper.
``Policy.from_pretrained`` loads such a folder (or a plain checkpoint folder), verifying the
weights and metadata hashes as ``Policy.load`` does and refusing a ``config.json`` that
describes another checkpoint. Uploading is the user's choice: ``Policy.push_to_hub``.

The card's metadata follows the Hub's model card specification
(https://huggingface.co/docs/hub/model-cards#model-card-metadata).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from dwamlib.model.checkpoint import CheckpointError, checkpoint_id
from dwamlib.model.config import ModelConfig
from dwamlib.utils.io import atomic_write_json, atomic_write_text

CONFIG, CARD = "config.json", "README.md"

# what every dwamlib build replaces of the paper's system (the README's "What stands in for the
# paper's parts"), and the variant-specific deviations below
SUBSTITUTIONS = (
    "The frozen video VAE is a small causal video VAE with Wan2.2's structure (2x2 patchify, "
    "causal 3D convolutions, 1 + 4k frames), pretrained on the simulator's video and frozen; "
    "not Wan2.2's VAE.",
    "The video expert is distilled from an in-project video DiT teacher of the same block "
    "design, not from Wan2.2-TI2V-5B.",
    "Instructions are encoded by the frozen all-MiniLM-L6-v2 sentence encoder (384-d), not "
    "UMT5-XXL.",
    "Trained and measured in dwamlib's MuJoCo FR3 simulator (the twelve moving-target tasks, "
    "20 Hz joint-position control, 64x64 cameras), not on a real FR3 or on DOMINO.",
)


def deviations(cfg: ModelConfig) -> list[str]:
    """How a policy of ``cfg`` differs from the paper's DynamicWAM (Sections 3-4)."""
    paper = ModelConfig.paper()
    out = list(SUBSTITUTIONS)
    sizes = ("video_layers", "video_dim", "action_layers", "action_dim", "latent_channels")
    small = {k: getattr(cfg, k) for k in sizes if getattr(cfg, k) != getattr(paper, k)}
    if small:
        shown = ", ".join(f"{k} {v} (paper {getattr(paper, k)})" for k, v in small.items())
        out.append(f"Sized for a 2-core CPU: {shown}.")
    if cfg.estimator is not None:
        reads = {
            "rgb": "the current frame and raw past frames",
            "flow": "the current frame and the flow renderings",
            "none": "the current frame",
        }[cfg.estimator_history]
        if cfg.estimator_kinematics:
            reads += " with the kinematic descriptors"
        out.append(
            "A target-estimator head the paper lacks: it reads "
            f"{reads} and hands the action expert an estimate of the target's position and "
            "velocity (dwamlib's docs/levers.md)."
        )
    return out


def _fmt(block: dict) -> str:
    lo, hi = block["sr_ci95"]
    return f"{block['sr']:.1f} [{lo:.1f}, {hi:.1f}]"


def results_table(block: dict) -> str:
    """A Markdown table of one policy's evaluation summary (``rollout.summarise``'s block):
    success rate with its 95 % Wilson interval and manipulation score, per level and overall."""
    rows = ["| | trials | SR % [95 % CI] | MS |", "|---|---:|---:|---:|"]
    for level, b in sorted(block.get("levels", {}).items()):
        rows.append(f"| Level {level} | {b['trials']} | {_fmt(b)} | {b['ms']:.1f} |")
    rows.append(f"| **overall** | {block['trials']} | {_fmt(block)} | {block['ms']:.1f} |")
    return "\n".join(rows)


def model_card(policy, recipe: dict | None = None, results: dict | None = None) -> str:
    """The ``README.md`` of a saved policy. ``recipe``: the build's recipe as data
    (``Recipe.to_dict``); ``results``: {"protocol": str, "summary": the policy's summarise block}
    measured on the evaluation protocol."""
    cfg = policy.cfg
    variant = cfg.variant
    tags = ["robotics", "dwamlib", "dynamicwam", "world-action-model", "franka-fr3"]
    tags += ["moving-targets", "flow-matching", "real-time-chunking"]
    meta = [
        "---",
        "library_name: dwamlib",
        "license: apache-2.0",
        "pipeline_tag: robotics",
        "tags:",
        *[f"- {t}" for t in tags],
        "---",
        "",
    ]
    inf = policy.inference
    body = [
        f"# DynamicWAM `{variant}` (dwamlib)",
        "",
        "A World-Action Model for grasping moving targets: a video expert and an action expert "
        "joined by joint world-action attention, with motion read through "
        + _channels(cfg)
        + ". Built and measured with dwamlib.",
        "",
        "## Use",
        "",
        "```python",
        "from dwamlib.deploy import LeRobotInterface",
        "from dwamlib.policy import Policy",
        "",
        'policy = Policy.from_pretrained("path/to/this/folder")',
        "chunk = policy(images, state, history, instruction)  # (H, 8) joint targets + gripper",
        "# or LeRobot's face, e.g. in the gymnasium suite (gymnasium.make('dwamlib/TTCube-v0'))",
        "action = LeRobotInterface(policy).select_action(observation)  # LeRobot-keyed dict",
        "```",
        "",
        f"- inputs: cameras {list(policy.cameras)} at {policy.image_size[0]}x"
        f"{policy.image_size[1]}, the FR3 state (7 joint positions, gripper opening), the "
        "instruction, and the head camera's motion history",
        f"- outputs: a chunk of {cfg.chunk} actions at 20 Hz (7 joint position targets in rad "
        "and the gripper command in [0, 1])",
        f"- inference (saved with the weights): start hold {inf.hold_start} s, "
        f"{inf.sampling_steps} sampling steps ({inf.cached_video_steps} with the full video "
        f"forward), initial-noise scale {inf.action_noise_scale}",
        "",
    ]
    if results is not None:
        body += [
            "## Measured",
            "",
            results.get("protocol", ""),
            "",
            results_table(results["summary"]),
            "",
        ]
    if recipe is not None:
        body += [
            "## Recipe",
            "",
            "```json",
            json.dumps(recipe, indent=1, sort_keys=True),
            "```",
            "",
        ]
    body += ["## Deviations from the paper", ""] + [f"- {d}" for d in deviations(cfg)] + [""]
    return "\n".join(meta + body)


def _channels(cfg: ModelConfig) -> str:
    """The motion channels a policy of ``cfg`` reads (the paper's Section 3.2 for flow and
    kinematic tokens; ``rgb_history`` is the raw-frame control)."""
    kind = cfg.history_kind
    parts = []
    if kind == "flow":
        parts.append(f"{cfg.history_count} optical-flow renderings encoded by the frozen VAE")
    elif kind == "rgb":
        parts.append(f"{cfg.history_count} raw past RGB frames (a control, not the paper's)")
    if cfg.uses_kinematic_tokens:
        parts.append(f"{cfg.history_count} 12-D kinematic tokens")
    return " and ".join(parts) if parts else "no motion input (the static control)"


def hub_config(policy) -> dict:
    """``config.json``: the architecture and inference settings, readable without dwamlib,
    and the identity of the checkpoint they describe."""

    return {
        "library_name": "dwamlib",
        "model_type": "dynamicwam",
        "variant": policy.cfg.variant,
        "cameras": list(policy.cameras),
        "motion_camera": policy.camera,
        "image_size": list(policy.image_size),
        "chunk_size": policy.cfg.chunk,
        "action_dim": policy.cfg.action_size,
        "fps": 20,
        "inference": asdict(policy.inference),
        "model": policy.cfg.to_dict(),
    }


def write_hub_files(folder: Path, policy, recipe=None, results=None) -> None:
    """``config.json`` (with the checkpoint's identity) and ``README.md`` beside a saved
    checkpoint in ``folder``."""
    config = {**hub_config(policy), "checkpoint_id": checkpoint_id(folder)}
    atomic_write_json(folder / CONFIG, config)
    atomic_write_text(folder / CARD, model_card(policy, recipe, results))


def check_hub_config(folder: Path) -> None:
    """Refuse a ``config.json`` that does not describe the checkpoint beside it."""
    path = folder / CONFIG
    if not path.exists():
        return
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path} is not valid JSON: {e}") from None
    have = checkpoint_id(folder)
    if config.get("checkpoint_id") != have:
        raise CheckpointError(
            f"{path} describes checkpoint {config.get('checkpoint_id')!r}, but the weights "
            f"beside it are {have!r}: save the folder again with Policy.save_pretrained"
        )
