"""The reference policies by name (the rows above and below the four DynamicWAM variants).

oracle_state              robot state + the true target position, velocity, yaw and the
                          yaw rate of its carrier + the grip point + the task: the ceiling of
                          the demonstrations (what a perfect perception would leave)
oracle_state_no_velocity  the same without the target's velocity and the yaw rate: the
                          motion-blind ceiling (it still sees where the target is)
oracle_token              the same without the target's yaw and the yaw rate: what
                          DynamicWAM's target estimate carries (the target's position
                          relative to the grip point and its velocity, ESTIMATE_FIELDS), so
                          its row is the ceiling of an action expert that reads that token
bc_image                  plain image behaviour cloning: the head frames at t and t - 4,
                          a conv encoder with spatial-softmax keypoints, random-shift
                          augmentation, the state and the task (robomimic / diffusion
                          policy style), the same chunked actions
"""

from __future__ import annotations

from dwamlib.baselines.policy import VELOCITY_FIELDS, YAW_FIELDS, ReferenceConfig
from dwamlib.fr3 import PRIVILEGED_FIELDS

REFERENCES: dict[str, ReferenceConfig] = {
    c.name: c
    for c in (
        ReferenceConfig("oracle_state", "state", PRIVILEGED_FIELDS),
        ReferenceConfig(
            "oracle_state_no_velocity",
            "state",
            tuple(f for f in PRIVILEGED_FIELDS if f not in VELOCITY_FIELDS),
        ),
        ReferenceConfig(
            "oracle_token",
            "state",
            tuple(f for f in PRIVILEGED_FIELDS if f not in YAW_FIELDS),
        ),
        ReferenceConfig("bc_image", "image", camera="head", width=256, depth=2),
    )
}


def get_reference(name: str) -> ReferenceConfig:
    if name not in REFERENCES:
        raise ValueError(f"unknown reference {name!r}; references: {list(REFERENCES)}")
    return REFERENCES[name]
