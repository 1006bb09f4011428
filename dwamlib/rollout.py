"""Episodes of a policy in the simulator, and the evaluation built on them: N trials per task on
fixed seeds disjoint from training (the paper's Sections 4-5 and appendix "Evaluation
Details").

``run_episode`` is the one episode runner: evaluation trials, the diagnostics, the target
estimator's rounds on the policy's own rollouts (``estimator_rollouts``) all run through it,
observing an episode through its hooks (``on_env``, ``on_tick``) and a query's target estimate
through ``EstimateProbe`` (a forward hook of the estimator), never by patching the policy.
Two loops stay apart by design: the scripted expert's collection (``dataset.collect
.record_episode``) acts every tick from the simulator's privileged state, not in chunks from
observations, and ``eval.gym.run_gym_episode`` is gymnasium's agent loop for policies from
outside the package (a test checks it reproduces this runner's episodes).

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
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from dwamlib.baselines import ReferencePolicy
from dwamlib.deploy.simulated import simulate_execution
from dwamlib.fr3 import relative_target
from dwamlib.model.checkpoint import checkpoint_id
from dwamlib.model.inputs import Normalizer
from dwamlib.policy import Policy
from dwamlib.rtc import EXECUTIONS
from dwamlib.sim import make_env
from dwamlib.sim.env import check_clock
from dwamlib.sim.tasks import TASKS
from dwamlib.train.estimator import EstimatorRecords, frame_bytes, target_norm_of
from dwamlib.utils.checks import is_count
from dwamlib.utils.io import exclusive
from dwamlib.utils.stats import wilson_interval

EVAL_SEED_OFFSET = 10_000  # collection uses seeds 0 .. episodes-1 per task
# seeds on which settings are chosen (the recipe's selection step), apart from the test seeds
# above: a table reported on EVAL_SEED_OFFSET.. was never used to choose what it reports
VALIDATION_SEED_OFFSET = 11_000
# the diagnostics' and the estimator rounds' episodes are cut at 8 s to keep them cheap (most
# grasps that succeed come within it); the evaluation protocol runs the task's 30 s
DIAGNOSTIC_SECONDS = 8.0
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
        return ReferencePolicy.load(folder)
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


def run_episode(
    policy,
    task: str,
    seed: int,
    cfg: EvalConfig | None = None,
    *,
    on_env: Callable | None = None,
    on_tick: Callable | None = None,
) -> tuple[dict, list]:
    """One episode of ``policy`` on ``task`` and ``seed`` under ``cfg`` (default: the
    synchronous protocol, held-out instructions, the task's 30 s), the trial's generator seeded
    by ``seed``; ``on_env(env)`` is called once the environment exists, before its reset, and
    ``on_tick(k, env)`` after every tick. Returns (the outcome and its metrics, as
    ``simulate_execution`` gives them; the environment's ``close_events``)."""
    cfg = cfg or EvalConfig()
    env = make_env(
        task,
        seed=seed,
        clock=cfg.clock,
        cameras=policy.cameras,
        image_size=policy.image_size,
        visual_shift=cfg.visual_shift,
        instructions=cfg.instructions,
    )
    if on_env is not None:
        on_env(env)
    try:
        out, _ = simulate_execution(
            policy,
            env,
            execution=cfg.execution,
            latency=cfg.latency if cfg.clock == "realtime" else 0.0,
            guided_cost=cfg.guided_cost,
            seed=seed,
            max_seconds=cfg.max_seconds,
            generator=torch.Generator().manual_seed(seed),
            on_tick=None if on_tick is None else lambda k, ex, trace: on_tick(k, env),
            action_noise=cfg.action_noise,
            command_filter=cfg.command_filter,
        )
        return out, list(env.close_events)
    finally:
        env.close()


def run_trial(job: tuple) -> dict:
    """One evaluation trial: job = (name, policy folder, task, seed, EvalConfig as dict)."""
    name, folder, task, seed, cfgd = job
    cfg = EvalConfig(**cfgd)
    torch.set_num_threads(1)
    out, _ = run_episode(_load(folder, cfg.num_steps), task, seed, cfg)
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


class EstimateProbe:
    """Wraps a policy's ``TargetEstimator`` while it drives: at every query it records the
    truth (the environment's target state relative to the grip point, standardised with ``norm``)
    beside the estimate, with ``keep_inputs`` also the estimator's inputs (for
    ``dwamlib.train.estimator``), and with ``oracle`` returns the truth plus N(0, noise^2) instead
    of the estimate; with ``truth_fields`` (indices into ``ESTIMATE_FIELDS``) it returns the
    estimate with those fields replaced by the truth (which of the estimate's errors cost the
    grasps?), with ``truth_queries`` = n only at each episode's first n queries (is it the first
    query's error?), and with ``truth_range`` = (lo, hi) m the truth in every field at the queries
    whose target lies that far from the grip point alone (is it the estimate of the final approach,
    where the arm hides the target from the head camera?). ``install()`` / ``remove()`` add and
    remove it as a forward hook of the estimator (``torch.nn.Module.register_forward_hook``: the
    model is not changed); set ``env`` to the episode's environment before it runs
    (``run_episode(on_env=...)``)."""

    def __init__(
        self,
        policy,
        norm: Normalizer,
        *,
        oracle: bool = False,
        noise: float = 0.0,
        seed: int = 0,
        keep_inputs: bool = False,
        truth_fields: tuple[int, ...] = (),
        truth_queries: int = 0,
        truth_range: tuple[float, float] | None = None,
    ):
        self.estimator = policy.model.action.target_estimator
        if self.estimator is None:
            raise ValueError("the policy has no target estimator (ModelConfig.estimator)")
        self.norm, self.oracle, self.noise, self.keep_inputs = norm, oracle, noise, keep_inputs
        self.truth_fields, self.truth_queries = list(truth_fields), int(truth_queries)
        if oracle and self.truth_fields:
            raise ValueError("an oracle probe returns the truth in every field: no truth_fields")
        if self.truth_queries < 0:
            raise ValueError(f"truth_queries must be >= 0 (0: every query), got {truth_queries!r}")
        if truth_range is not None:
            if oracle or self.truth_fields:
                raise ValueError("truth_range replaces every field by range: no oracle or fields")
            lo, hi = truth_range
            if not 0 <= lo < hi:
                raise ValueError(
                    f"truth_range must be (lo, hi) m with 0 <= lo < hi, got {truth_range}"
                )
        self.truth_range = truth_range
        self.rng = np.random.default_rng(seed)
        self._env, self.episode_queries = None, 0
        self.rows: list[tuple[float, np.ndarray, np.ndarray]] = []  # (time, truth, estimate)
        # (image (3 (1 + K'), H, W) uint8, kinematics (K (12 + 2),) or None)
        self.inputs: list[tuple] = []
        self._handle = None

    @property
    def env(self):
        return self._env

    @env.setter
    def env(self, env) -> None:  # a new episode
        self._env, self.episode_queries = env, 0

    def install(self) -> EstimateProbe:
        if self._handle is None:
            self._handle = self.estimator.register_forward_hook(self._hook)
        return self

    def remove(self) -> None:
        if self._handle is not None:
            self._handle.remove()
            self._handle = None

    def _hook(self, module, args, output):
        """The estimate a query reads: the estimator's ``output`` for the frame and
        descriptors ``args``, recorded beside the truth and replaced by it where asked."""
        image, kinematics = args[0], (args[1] if len(args) > 1 else None)
        rel = relative_target(self.env.privileged_state())
        truth = self.norm.normalise(rel[None])
        if self.oracle:
            est = torch.as_tensor(
                truth + self.noise * self.rng.standard_normal(truth.shape), dtype=torch.float32
            ).to(image)
        else:
            est = output
            n = self.truth_queries
            if self.truth_fields and (not n or self.episode_queries < n):
                est = est.detach().clone()
                f = self.truth_fields
                est[0, f] = torch.as_tensor(truth[0, f], dtype=est.dtype, device=est.device)
            if self.truth_range is not None:
                lo, hi = self.truth_range
                if lo <= float(np.linalg.norm(rel[:3])) < hi:
                    est = torch.as_tensor(truth, dtype=est.dtype).to(est.device)
        self.episode_queries += 1
        self.rows.append((self.env.time, truth[0], est[0].detach().cpu().numpy()))
        if self.keep_inputs:  # as the records keep them: uint8 frames
            self.inputs.append(
                (
                    frame_bytes(image[0]).cpu(),
                    None if kinematics is None else kinematics[0].detach().cpu(),
                )
            )
        return est

    def errors(self) -> dict:
        """The estimate's errors over the recorded queries: ``error_std`` (standardised RMS over
        the fields), ``position_cm`` (median horizontal position error), and per query time (s)
        ``position_cm_by_time`` (its median), ``velocity_cm_s_by_time`` (the median horizontal
        velocity error) and ``along_cm_by_time`` (the mean position error along the target's
        true direction of motion: negative when the estimate trails the target)."""
        times = np.array([r[0] for r in self.rows])
        truth = np.stack([r[1] for r in self.rows])
        est = np.stack([r[2] for r in self.rows])
        std, mean = np.asarray(self.norm.std), np.asarray(self.norm.mean)
        err = (est - truth) * std
        pos = 100 * np.linalg.norm(err[:, :2], axis=1)
        vel = 100 * np.linalg.norm(err[:, 3:5], axis=1)
        v = (truth * std + mean)[:, 3:5]
        speed = np.linalg.norm(v, axis=1)
        moving = speed > 1e-3
        along = 100 * (err[:, :2] * v).sum(1) / np.where(moving, speed, 1.0)

        def per_time(x, stat, mask=None):
            m = np.ones(len(x), bool) if mask is None else mask
            return {
                f"{t:.2f}": float(stat(x[np.isclose(times, t) & m]))
                for t in np.unique(times)
                if (np.isclose(times, t) & m).any()
            }

        return {
            "error_std": float(np.sqrt(((est - truth) ** 2).mean())),
            "position_cm": float(np.median(pos)),
            "position_cm_by_time": per_time(pos, np.median),
            "velocity_cm_s_by_time": per_time(vel, np.median),
            "along_cm_by_time": per_time(along, np.mean, moving),
        }


def run_with_probe(
    policy,
    probe: EstimateProbe,
    tasks,
    seeds,
    max_seconds: float,
    visual_shift: str | None = None,
    desc: str | None = None,
) -> tuple:
    """Synchronous-protocol episodes of ``policy`` on ``tasks`` x ``seeds`` (in scenes changed
    by ``visual_shift``) with ``probe`` installed: (successes, trials). With ``desc``, a
    progress bar of that name shows the trials and the success rate so far."""
    wins = trials = 0
    cfg = EvalConfig(max_seconds=max_seconds, visual_shift=visual_shift)
    episodes = [(task, seed) for task in tasks for seed in seeds]
    bar = tqdm(episodes, desc=desc, unit="trial", disable=desc is None)
    probe.install()
    try:
        for task, seed in bar:
            res, _ = run_episode(policy, task, seed, cfg, on_env=lambda e: setattr(probe, "env", e))
            wins += bool(res["success"])
            trials += 1
            bar.set_postfix(sr=f"{100 * wins / trials:.0f}%")
    finally:
        probe.remove()
    return wins, trials


def estimator_rollouts(
    policy,
    tasks: Sequence[str],
    seeds: Sequence[int],
    *,
    norm: Normalizer | None = None,
    max_seconds: float = DIAGNOSTIC_SECONDS,
    visual_shift: str | None = None,
    progress: bool = True,
) -> tuple[EstimatorRecords, dict]:
    """Let ``policy`` (with a target estimator) drive ``tasks`` x ``seeds`` (synchronous
    protocol, held-out instructions) and keep every query's estimator inputs with the true
    target state (standardised with ``norm``, by default the policy's ``meta["target_norm"]``):
    (the records,
    {"successes", "trials" and the estimate's errors as ``estimate_study`` reports them}).
    ``visual_shift="randomised"`` drives in randomised scenes (``dwamlib.sim.scene
    .random_style``): records that teach the estimator to ignore colours and lights."""
    norm = norm or target_norm_of(policy)
    probe = EstimateProbe(policy, norm, keep_inputs=True)
    wins = trials = 0
    episode: list[int] = []
    jobs = [(t, s) for t in tasks for s in seeds]
    for i, (task, seed) in enumerate(tqdm(jobs, desc="estimator rollouts", disable=not progress)):
        before = len(probe.rows)
        w, n = run_with_probe(policy, probe, [task], [seed], max_seconds, visual_shift)
        wins, trials = wins + w, trials + n
        episode += [i] * (len(probe.rows) - before)
    kins = [i[1] for i in probe.inputs]
    recs = EstimatorRecords(
        torch.from_numpy(np.stack([r[1] for r in probe.rows])).float(),
        torch.tensor([r[0] for r in probe.rows], dtype=torch.float32),
        torch.tensor(episode, dtype=torch.long),
        torch.stack([i[0] for i in probe.inputs]),
        None if kins[0] is None else torch.stack(kins),
    )
    return recs, {"successes": wins, "trials": trials, **probe.errors()}
