"""Real-time chunking (RTC) and the rolling action queue (the paper's Section 3.4; `docs/rtc.md`).

``prefix_weights``, ``guidance_weight`` and ``guided_denoise`` implement guided inpainting in
dwamlib's sigma convention; ``hard_masked_denoise``, ``naive_denoise`` and ``blend_chunks`` are the
baselines. The contract (``dwamlib.rtc.contract``): ``EXECUTIONS`` names how chunks are run,
``RTCConfig`` holds the numbers (H, s, d, beta, overlap; ``reference()`` and ``paper()``),
``make_prefix`` aligns the previous plan with a new chunk and weights it. ``ActionQueue`` and
``LatencyTracker`` run chunks at the control rate.
"""

from dwamlib.rtc.contract import (
    EXECUTIONS,
    JOINS,
    RTCConfig,
    RTCPrefix,
    check_execution,
    make_prefix,
)
from dwamlib.rtc.guidance import (
    SCHEDULES,
    blend_chunks,
    blend_weights,
    guidance_weight,
    guided_denoise,
    guided_step_velocity,
    hard_masked_denoise,
    naive_denoise,
    prefix_weights,
)
from dwamlib.rtc.queue import ActionQueue, LatencyTracker, delay_steps

__all__ = [
    "EXECUTIONS",
    "JOINS",
    "SCHEDULES",
    "ActionQueue",
    "LatencyTracker",
    "RTCConfig",
    "RTCPrefix",
    "blend_chunks",
    "blend_weights",
    "check_execution",
    "delay_steps",
    "guidance_weight",
    "guided_denoise",
    "guided_step_velocity",
    "hard_masked_denoise",
    "make_prefix",
    "naive_denoise",
    "prefix_weights",
]
