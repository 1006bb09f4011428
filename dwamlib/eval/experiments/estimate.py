"""Diagnostic ``estimate``: how good the full policy's target estimate is, and what a better one
would buy (a deviation from the paper; docs/levers.md).

The full variant drives the synchronous protocol's trials three ways: with its own estimate
(``learned``), with the true target state in its state token plus N(0, sigma^2) in standardised
units (``oracle``, one row per sigma: the noise curve), and with the true position or the true
velocity alone (``partial``): which of the estimate's errors costs the grasps. Every row also
reports the estimate's error against the simulator's truth in closed loop
(``dwamlib.eval.diagnostics.estimate_study``).
"""

from __future__ import annotations

from pathlib import Path

from dwamlib.eval.diagnostics import estimate_study
from dwamlib.eval.protocol import Protocol
from dwamlib.eval.tables import Column, number
from dwamlib.eval.tables import table as make_table
from dwamlib.rollout import DIAGNOSTIC_SECONDS
from dwamlib.train.pipeline import policy_dir
from dwamlib.utils.stats import wilson_interval

NOISES = (0.0, 0.25, 0.5, 1.0)  # standardised std of the truth's noise: the noise curve


def inputs(runs: Path) -> dict:
    folder = policy_dir(runs, "full")
    if not (folder / "weights.safetensors").exists():
        raise FileNotFoundError(f"no trained full policy under {runs}")
    return {"policy": folder}


def run(protocol: Protocol, policy: Path) -> dict:
    out = estimate_study(
        policy,
        list(protocol.tasks),
        protocol.trials,
        NOISES,
        max_seconds=protocol.max_seconds or DIAGNOSTIC_SECONDS,
        partial=True,
    )
    return {"policy": str(policy), "trials_per_task": protocol.trials, **out}


def rows(result: dict) -> dict[str, dict]:
    """The study's blocks, one per row: the estimate, the truth at each noise, the partial
    truths."""
    out = {"estimate": result["learned"]}
    out.update({f"truth + N(0, {s}^2)": b for s, b in result["oracle"].items()})
    part = result.get("partial", {})
    labels = {
        "position": "true position, estimated velocity",
        "velocity": "estimated position, true velocity",
        "velocity_first": "true velocity at the first query only",
    }
    out.update({labels[k]: b for k, b in part.items() if k in labels})
    return out


def _sr(_: str, b: dict) -> str:
    lo, hi = wilson_interval(b["successes"], b["trials"])
    return f"{100 * b['sr']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def table(result: dict) -> str:
    columns = [
        Column("the state token reads", lambda n, _: n),
        Column("SR % [95% CI]", _sr),
        Column("successes / trials", lambda _, b: f"{b['successes']} / {b['trials']}"),
        Column("estimate's position error (median cm)", number("position_cm")),
        Column("error (standardised RMS)", number("error_std", ".2f")),
    ]
    return make_table(rows(result), columns)


def summary(result: dict) -> dict:
    keep = ("successes", "trials", "sr", "position_cm", "error_std")
    return {"estimate": {n: {k: b[k] for k in keep} for n, b in rows(result).items()}}


def figure(result: dict):
    """The noise curve: success against the truth's noise, the estimate's own success and its
    closed-loop error marked on it."""
    from matplotlib.figure import Figure

    noises = sorted(result["oracle"], key=float)
    sr = [100 * result["oracle"][s]["sr"] for s in noises]
    own = result["learned"]
    fig = Figure(figsize=(5.5, 3.4))
    ax = fig.add_subplot()
    ax.plot([float(s) for s in noises], sr, "o-", label="true target + noise")
    ax.axhline(100 * own["sr"], color="C1", ls="--", label="its own estimate")
    ax.axvline(own["error_std"], color="C1", ls=":", label="its estimate's error")
    ax.set_xlabel("noise on the true target (standardised std)")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
