"""Deployment: the ``Robot`` interface, the safety layer and the real-time runtime.

``RealCore`` runs a policy on a robot at 20 Hz on the wall clock with inference in its own
thread; ``simulate_execution`` runs the same execution logic on the simulator's clock with a
measured or injected latency; ``execution_metrics`` turns a ``Trace`` into the execution-ablation
numbers (DESIGN section 6; the paper's "Effect of Real-Time Execution Components").
"""

from dwamlib.deploy.core import (
    EXECUTIONS,
    ChunkExecutor,
    InferenceError,
    RealCore,
    Trace,
    execution_metrics,
    simulate_execution,
)
from dwamlib.deploy.robot import MujocoRobot, Robot, SafetyLayer

__all__ = [
    "EXECUTIONS",
    "ChunkExecutor",
    "InferenceError",
    "MujocoRobot",
    "RealCore",
    "Robot",
    "SafetyLayer",
    "Trace",
    "execution_metrics",
    "simulate_execution",
]
