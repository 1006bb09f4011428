"""Real-time chunking (RTC) and the rolling action queue (DESIGN section 6).

``prefix_weights``, ``guidance_weight`` and ``guided_denoise`` implement guided inpainting in
dwamlib's sigma convention; ``hard_masked_denoise``, ``naive_denoise`` and ``blend_chunks`` are the
baselines; ``RTCConfig`` holds the settings; ``ActionQueue`` and ``LatencyTracker`` run chunks at
the control rate.
"""

from dwamlib.rtc.guidance import (
    METHODS,
    SCHEDULES,
    RTCConfig,
    blend_chunks,
    blend_weights,
    guidance_weight,
    guided_denoise,
    guided_step_velocity,
    hard_masked_denoise,
    naive_denoise,
    prefix_weights,
)
from dwamlib.rtc.queue import ActionQueue, LatencyTracker

__all__ = [
    "METHODS",
    "SCHEDULES",
    "ActionQueue",
    "LatencyTracker",
    "RTCConfig",
    "blend_chunks",
    "blend_weights",
    "guidance_weight",
    "guided_denoise",
    "guided_step_velocity",
    "hard_masked_denoise",
    "naive_denoise",
    "prefix_weights",
]
