"""The dual-path motion representation (paper "History-Flow Conditioning", "Kinematic Token
Conditioning", appendix "Motion Representation Construction"; the paper's Section 3.2).

- ``masked_flow`` / ``render_flow``: forward-backward-checked Farneback flow and its rendering
  rho, the history-flow frames that the frozen video VAE encodes (where motion is);
- ``interval_statistics`` / ``kinematic_descriptors``: the 12-D descriptors that become the action
  expert's kinematic tokens (how far and how fast);
- ``motion_observation``, ``precompute_episode``, ``MotionHistory``: the K history intervals at a
  chunk boundary, from scratch, for a whole episode at once, and streaming on a running robot;
- ``DescriptorStats``: standardisation statistics stored with checkpoints.

numpy and OpenCV only.
"""

from dwamlib.motion.config import MotionConfig
from dwamlib.motion.descriptors import (
    DESCRIPTOR_NAMES,
    DESCRIPTOR_UNITS,
    DescriptorStats,
    kinematic_descriptors,
)
from dwamlib.motion.flow import (
    MaskedFlow,
    farneback,
    forward_backward_mask,
    interval_statistics,
    masked_flow,
    masked_flow_from_fields,
    render_flow,
    render_scale,
    to_flow_gray,
)
from dwamlib.motion.history import (
    EpisodeMotion,
    MotionHistory,
    MotionObservation,
    history_ends,
    history_intervals,
    motion_observation,
    past_frames,
    precompute_episode,
)

__all__ = [
    "DESCRIPTOR_NAMES",
    "DESCRIPTOR_UNITS",
    "DescriptorStats",
    "EpisodeMotion",
    "MaskedFlow",
    "MotionConfig",
    "MotionHistory",
    "MotionObservation",
    "farneback",
    "forward_backward_mask",
    "history_ends",
    "history_intervals",
    "interval_statistics",
    "kinematic_descriptors",
    "masked_flow",
    "masked_flow_from_fields",
    "motion_observation",
    "past_frames",
    "precompute_episode",
    "render_flow",
    "render_scale",
    "to_flow_gray",
]
