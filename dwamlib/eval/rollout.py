"""Rollout evaluation: N trials per task on fixed seeds disjoint from training (the paper's
Sections 4-5 and appendix "Evaluation Details").

A trial is one episode of a saved policy on one task and seed under an ``EvalConfig``: the clock
(``frozen``: the world frozen while the policy infers, 16 actions executed per query, DOMINO's
protocol; ``realtime``: the world moves on by the measured or injected latency), the execution
mode (``dwamlib.rtc.EXECUTIONS``), a visual shift and the instruction split (held out by
default). Trials run in parallel processes and are appended to a JSON-lines file as they finish,
so an interrupted evaluation resumes where it stopped. ``summarise`` reports successes / trials,
the success rate with its Wilson 95 % interval and the manipulation score, overall, per level and
per task, and the failure taxonomy of the failed trials.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from dwamlib.sim.tasks import TASKS
from dwamlib.utils.checks import is_count
from dwamlib.utils.io import exclusive
from dwamlib.utils.stats import wilson_interval

EVAL_SEED_OFFSET = 10_000  # collection uses seeds 0 .. episodes-1 per task
# seeds on which settings are chosen (the recipe's selection step), apart from the test seeds
# above: a table reported on EVAL_SEED_OFFSET.. was never used to choose what it reports
VALIDATION_SEED_OFFSET = 11_000
_POLICIES: dict = {}  # per worker process: each policy is loaded once


@dataclass(frozen=True)
class EvalConfig:
    clock: str = "frozen"
    execution: str = "sync"
    latency: float | None = None  # s injected per query; None: measured (realtime clock)
    visual_shift: str | None = None
    instructions: str = "held_out"
    max_seconds: float | None = None  # None: the task's 30 s
    num_steps: int | None = None  # denoising steps (None: the model's 10)
    # a guided query's latency / an unguided one's (None: measured in each worker process)
    guided_cost: float | None = None
    action_noise: float = 0.0  # rad: N(0, .) added to every executed joint target
    # the safety layer also limits acceleration and jerk (RealCore's filter on a real arm)
    command_filter: bool = False

    def __post_init__(self):
        from dwamlib.rtc import EXECUTIONS
        from dwamlib.sim.env import check_clock

        check_clock(self.clock)
        if self.execution not in EXECUTIONS:
            raise ValueError(f"EvalConfig.execution must be one of {list(EXECUTIONS)}")
        if self.latency is not None and not (np.isfinite(self.latency) and self.latency >= 0):
            raise ValueError(f"EvalConfig.latency must be >= 0 s, got {self.latency!r}")
        if self.max_seconds is not None and not (
            np.isfinite(self.max_seconds) and self.max_seconds > 0
        ):
            raise ValueError(
                f"EvalConfig.max_seconds must be a time > 0 s (None: the task's 30 s), "
                f"got {self.max_seconds!r}"
            )
        if self.num_steps is not None and not is_count(self.num_steps):
            raise ValueError(
                f"EvalConfig.num_steps must be an integer >= 1 (None: the model's), "
                f"got {self.num_steps!r}"
            )
        if not (np.isfinite(self.action_noise) and self.action_noise >= 0):
            raise ValueError(f"EvalConfig.action_noise must be >= 0 rad, got {self.action_noise!r}")
        if self.guided_cost is not None and not (
            np.isfinite(self.guided_cost) and self.guided_cost > 0
        ):
            raise ValueError(f"EvalConfig.guided_cost must be > 0, got {self.guided_cost!r}")

    def key(self) -> str:
        d = asdict(self)
        for late in ("action_noise", "command_filter"):  # added later: absent at their
            if not d[late]:  # defaults, so older trials match
                del d[late]
        return json.dumps(d, sort_keys=True)


def is_reference(folder: str | Path) -> bool:
    """Whether the policy in ``folder`` is a reference policy (``dwamlib.baselines``), by its
    metadata alone (nothing is loaded)."""
    meta = json.loads((Path(folder) / "meta.json").read_text())
    return meta.get("kind") == "dwamlib-reference"


def load_any_policy(folder: str | Path):
    """A DynamicWAM policy or a reference policy (``dwamlib.baselines``), by its metadata."""
    if is_reference(folder):
        from dwamlib.baselines import ReferencePolicy

        return ReferencePolicy.load(folder)
    from dwamlib.policy import Policy

    return Policy.load(folder)


def _load(folder: str, num_steps: int | None = None):
    """The policy in ``folder`` (loaded once per worker process), with ``num_steps`` denoising
    steps where given (``EvalConfig.num_steps``; a DynamicWAM policy's sampler setting)."""
    key = (folder, num_steps)
    if key not in _POLICIES:
        policy = load_any_policy(folder)
        if num_steps is not None:
            if not hasattr(policy, "with_sampler"):
                raise ValueError(f"{folder} is a reference policy: it has no denoising steps")
            cached = min(policy.sampler.cached_video_steps, num_steps)
            policy.with_sampler(sampling_steps=num_steps, cached_video_steps=cached)
        _POLICIES[key] = policy
    return _POLICIES[key]


def run_trial(job: tuple) -> dict:
    """One episode: job = (name, policy folder, task, seed, EvalConfig as dict)."""
    from dwamlib.deploy.simulated import simulate_execution
    from dwamlib.sim import make_env

    name, folder, task, seed, cfgd = job
    cfg = EvalConfig(**cfgd)
    torch.set_num_threads(1)
    policy = _load(folder, cfg.num_steps)
    env = make_env(
        task,
        seed=seed,
        clock=cfg.clock,
        cameras=policy.cameras,
        image_size=policy.image_size,
        visual_shift=cfg.visual_shift,
        instructions=cfg.instructions,
    )
    lat = cfg.latency if cfg.clock == "realtime" else 0.0
    out, trace = simulate_execution(
        policy,
        env,
        execution=cfg.execution,
        latency=lat,
        guided_cost=cfg.guided_cost,
        seed=seed,
        max_seconds=cfg.max_seconds,
        generator=torch.Generator().manual_seed(seed),
        action_noise=cfg.action_noise,
        command_filter=cfg.command_filter,
    )
    env.close()
    out.update(name=name, task=task, level=TASKS[task].level, seed=seed, config=cfg.key())
    return out


# what every trial row holds (``run_trial``); a line without them is not one
TRIAL_KEYS = frozenset({"name", "task", "seed", "success", "config"})


def _read_rows(path: Path) -> list[dict]:
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:  # a line cut by an interruption: run that trial again
                continue
            if isinstance(row, dict) and TRIAL_KEYS <= row.keys():
                rows.append(row)  # anything else is not a trial of ours: run it again

    return rows


def evaluate(
    policies: dict[str, str | Path],
    tasks: list[str],
    trials: int,
    cfg: EvalConfig | None = None,
    *,
    out: str | Path | None = None,
    workers: int | None = None,
    progress: bool = True,
    desc: str = "evaluate",
    seed_offset: int = EVAL_SEED_OFFSET,
) -> list[dict]:
    """Every (policy, task, trial) episode under ``cfg``; rows as dicts (see ``summarise``).

    ``policies`` maps a name (e.g. a variant) to a policy folder. Seeds are
    ``seed_offset + i`` for trial i (the test seeds ``EVAL_SEED_OFFSET`` by default;
    ``VALIDATION_SEED_OFFSET`` for choosing settings), the same for every policy. With ``out``
    (a .jsonl file) finished trials are kept and skipped on a rerun of the same protocol
    (``EvalConfig``) with the same policy (``checkpoint_id``: its weights and metadata); another
    policy under the same name is evaluated anew; only the rows of the seeds asked for return.
    """
    cfg = cfg or EvalConfig()
    for t in tasks:
        if t not in TASKS:
            raise ValueError(f"unknown task {t!r}; tasks: {list(TASKS)}")
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    for name, folder in policies.items():
        if not (Path(folder) / "weights.safetensors").exists():
            raise FileNotFoundError(f"policy {name!r}: {folder} has no weights.safetensors")
    path = Path(out) if out is not None else None
    if path is None:
        return _evaluate(policies, tasks, trials, cfg, None, workers, progress, desc, seed_offset)
    with exclusive(path, "another evaluation"):  # two writers of one trial file are refused
        return _evaluate(policies, tasks, trials, cfg, path, workers, progress, desc, seed_offset)


def _evaluate(policies, tasks, trials, cfg, path, workers, progress, desc, seed_offset):
    from dwamlib.model.checkpoint import checkpoint_id

    done = _read_rows(path) if path is not None else []
    key = cfg.key()
    # a trial is reused only for the same protocol and the same policy (its weights and
    # metadata hashes), never for another policy trained into the same name
    ids = {name: checkpoint_id(folder) for name, folder in policies.items()}

    def reusable(r):
        return r.get("config") == key and ids.get(r["name"]) == r.get("policy_id")

    seeds = range(seed_offset, seed_offset + trials)  # the rows asked for, and no others
    # one row per (policy, task, seed): a file written twice over holds a trial once
    kept = {
        (r["name"], r["task"], r["seed"]): r
        for r in done
        if reusable(r) and r["task"] in tasks and r["seed"] in seeds
    }
    jobs = [
        (name, str(folder), t, seed_offset + i, asdict(cfg))
        for name, folder in policies.items()
        for t in tasks
        for i in range(trials)
        if (name, t, seed_offset + i) not in kept
    ]
    rows = list(kept.values())
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
    sink = open(path, "a") if path is not None else None  # noqa: SIM115
    bar = tqdm(total=len(jobs), desc=desc, unit="trial", disable=not progress or not jobs)
    workers = max(1, min(workers or (os.cpu_count() or 1), len(jobs) or 1))

    def keep(r):
        r["policy_id"] = ids[r["name"]]
        rows.append(r)
        if sink is not None:
            sink.write(json.dumps(r) + "\n")
            sink.flush()
            os.fsync(sink.fileno())
        bar.update()
        bar.set_postfix(sr=f"{100 * np.mean([x['success'] for x in rows]):.0f}%")

    try:
        if workers == 1:
            for j in jobs:
                keep(run_trial(j))
        elif jobs:
            # spawn: the parent may have run OpenMP (training) and forking it is not safe
            with mp.get_context("spawn").Pool(workers) as pool:
                for r in pool.imap_unordered(run_trial, jobs):
                    keep(r)
    finally:
        bar.close()
        if sink is not None:
            sink.close()
    order = {n: i for i, n in enumerate(policies)}
    rows.sort(key=lambda r: (order[r["name"]], tasks.index(r["task"]), r["seed"]))
    return rows


def _block(rows: list[dict]) -> dict:
    n, k = len(rows), sum(bool(r["success"]) for r in rows)
    lo, hi = wilson_interval(k, n)
    return {
        "successes": k,
        "trials": n,
        "sr": 100.0 * k / n if n else float("nan"),
        "sr_ci95": [100.0 * lo, 100.0 * hi],
        "ms": float(np.mean([r["manipulation_score"] for r in rows])) if n else float("nan"),
    }


def _mean(rows, key):
    v = [r[key] for r in rows if isinstance(r.get(key), int | float) and np.isfinite(r[key])]
    return float(np.mean(v)) if v else float("nan")


def summarise(rows: list[dict], by: str = "name", extra: tuple[str, ...] = ()) -> dict:
    """{group: {successes, trials, sr, sr_ci95, ms, levels: {1: ...}, tasks: {...}, failures}}
    with sr in percent; ``extra`` adds the mean of further per-trial numbers (e.g. gap_ms)."""
    out = {}
    for g in dict.fromkeys(r[by] for r in rows):
        rs = [r for r in rows if r[by] == g]
        block = _block(rs)
        block["levels"] = {
            str(lv): _block([r for r in rs if r["level"] == lv])
            for lv in sorted({r["level"] for r in rs})
        }
        block["tasks"] = {
            t: _block([r for r in rs if r["task"] == t])
            for t in dict.fromkeys(r["task"] for r in rs)
        }
        fails = [r.get("failure_reason") or "other" for r in rs if not r["success"]]
        block["failures"] = {f: fails.count(f) for f in sorted(set(fails))}
        for key in extra:
            block[key] = _mean(rs, key)
        out[g] = block
    return out
