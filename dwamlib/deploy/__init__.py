"""Deployment: the ``Robot`` interface, the safety layer and the real-time runtime.

``RealCore`` runs a policy on a robot at 20 Hz on the wall clock with the policy in its own process
(``InferenceProcess``); ``simulate_execution`` runs the same execution logic on the simulator's
clock with a measured or injected latency; ``execution_metrics`` turns a ``Trace`` into the
execution-ablation numbers (the paper's Section 3.4; the paper's "Effect of Real-Time Execution
Components"). ``LeRobotInterface`` gives any policy LeRobot's ``select_action`` /
``predict_action_chunk`` face.

    executor.py     ChunkExecutor (the logic every runner shares), Trace, execution_metrics,
                    measure_guided_cost
    realtime.py     RealCore: the wall clock, the policy in its own process, the watchdog
    simulated.py    simulate_execution: the simulator's clock, measured or injected latency
    inference.py    InferenceProcess: the policy's child process
    robot.py        the Robot interface and the SafetyLayer
    lerobot.py      LeRobotInterface
"""

from dwamlib.deploy.executor import ChunkExecutor, Trace, execution_metrics, measure_guided_cost
from dwamlib.deploy.inference import InferenceError, InferenceProcess
from dwamlib.deploy.lerobot import LeRobotInterface
from dwamlib.deploy.realtime import RealCore
from dwamlib.deploy.robot import Robot, SafetyLayer
from dwamlib.deploy.simulated import simulate_execution
from dwamlib.rtc import EXECUTIONS

__all__ = [
    "EXECUTIONS",
    "ChunkExecutor",
    "InferenceError",
    "InferenceProcess",
    "LeRobotInterface",
    "RealCore",
    "Robot",
    "SafetyLayer",
    "Trace",
    "execution_metrics",
    "measure_guided_cost",
    "simulate_execution",
]
