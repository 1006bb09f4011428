"""On-policy data for the target estimator of a token policy (a lever of issue 15, not in the
paper).

A token policy (``ModelConfig.aux_target_mode = "token"``) estimates where the target is
relative to its grip point from the condition latents. The estimate is accurate on the
demonstrated states and drifts once the policy's own actions leave them
(``dwamlib.eval.diagnostics.target_token_study``: 3 cm at the first query, 6 cm 1.6 s later).
The standard remedy is DAgger, and for the estimator it is cheap: the simulator knows the true
target state of every state the policy visits, and the policy computes the estimator's inputs at
every query anyway. ``collect`` lets the policy drive (synchronous protocol, seeds of its own, not
the evaluation's) and keeps each query's estimator inputs with the truth; ``fit`` trains the
estimator alone on them, the rest of the policy untouched::

    recs = collect(policy, TASKS, seeds=range(20000, 20020))
    report = fit(policy, recs, steps=1500)
    policy.save("runs/levers/L8e1/policy")

``first_queries`` keeps each rollout's first query alone and ``first_query_items`` finds the same
state in held demonstrations: the arm holds its start pose until then, so those records are the
same for every policy and cost a fraction of a rollout.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from dwamlib.choices import ESTIMATOR_BRANCH_NAMES, check_names
from dwamlib.fr3 import CONTROL_DT
from dwamlib.model.dynamicwam import kinematic_input
from dwamlib.model.inputs import Normalizer
from dwamlib.utils.augment import colour_jitter, shift_crop

# seeds of estimator rollouts: apart from the demonstrations' (0..) and the evaluation's (10000..)
ESTIMATOR_SEED_OFFSET = 20000
# seeds of first-query records (``first_queries``): apart from the rollouts' (20000..)
FIRST_QUERY_SEED_OFFSET = 30000


@dataclass
class EstimatorRecords:
    """Estimator inputs of visited states with their truth: cond (N, C, Fc, h, w), frame
    (N, C, 1, h, w) or None, state (N, S) normalised, truth (N, 6) standardised, time (N,) s,
    episode (N,) an index per rollout (for held-out splits by episode), image (N, 3, H', W')
    uint8 or None (the observation frame, for an estimator that reads pixels), kinematics
    (N, K (12 + 2)) or None (the descriptors as ``kinematic_input`` gives them, for an
    estimator that reads them: ``ModelConfig.estimator_kinematics``)."""

    cond: torch.Tensor
    frame: torch.Tensor | None
    state: torch.Tensor
    truth: torch.Tensor
    time: torch.Tensor
    episode: torch.Tensor
    image: torch.Tensor | None = None
    kinematics: torch.Tensor | None = None

    FIELDS = ("cond", "frame", "state", "truth", "time", "episode", "image", "kinematics")
    OPTIONAL = ("frame", "image", "kinematics")

    def __len__(self) -> int:
        return self.cond.shape[0]

    def __getitem__(self, idx) -> EstimatorRecords:
        return EstimatorRecords(
            *(None if (v := getattr(self, k)) is None else v[idx] for k in self.FIELDS)
        )

    def for_estimator(self, cfg) -> EstimatorRecords:
        """The records without the optional inputs that ``cfg``'s estimator does not read (records
        of an estimator with more branches can then join those of one with fewer; the wrist
        frame's channels go for an estimator without ``aux_target_wrist``); an estimator
        without the latents' branch (``aux_target_latents=False``) keeps their shape with no
        channels, so records built without the VAE (``from_batcher``) join those of rollouts."""
        keep = {
            "frame": cfg.aux_target_frame,
            "image": cfg.aux_target_pixels,
            "kinematics": bool(cfg.estimator_kinematics),
        }
        if keep["kinematics"] and self.kinematics is None:
            raise ValueError(
                "the estimator reads the kinematic descriptors (ModelConfig.estimator_kinematics); "
                "the records carry none: records of another estimator's inputs"
            )
        out = replace(self, **{k: None for k, read in keep.items() if not read})
        if not cfg.aux_target_latents:
            out = replace(out, cond=self.cond[:, :0])
        if out.image is not None:  # the current frame, the past ones, the wrist's: 3 channels each
            k = cfg.estimator_history_frames
            want = 3 * (1 + k + int(cfg.aux_target_wrist))
            if out.image.shape[1] == want + 3 and not cfg.aux_target_wrist:
                out = replace(out, image=out.image[:, :-3])  # the wrist's, for one without it
            if out.image.shape[1] != want:
                raise ValueError(
                    f"the records hold frames of {out.image.shape[1]} channels, the estimator "
                    f"reads {want} (history frames: {cfg.estimator_history}, wrist: "
                    f"{cfg.aux_target_wrist}): records of another estimator's inputs"
                )
        return out

    def before_first_close(self, state_norm: Normalizer, open_above: float = 0.95):
        """The records of each episode before its gripper first closes (the opening, the state's
        last entry in robot units via ``state_norm``, first falls to ``open_above`` or below):
        the approach, where the estimate steers the grasp. After it the target rides in the hand
        or was knocked away, and its velocity jumps with the contacts (the truth's velocity error
        there is tens of times the approach's)."""
        opening = torch.from_numpy(state_norm.denormalise(self.state.numpy())[:, -1])
        keep = torch.zeros(len(self), dtype=torch.bool)
        for e in torch.unique(self.episode):
            idx = torch.nonzero(self.episode == e)[:, 0]
            idx = idx[torch.argsort(self.time[idx], stable=True)]
            shut = torch.nonzero(opening[idx] <= open_above)[:, 0]
            keep[idx[: int(shut[0]) if len(shut) else len(idx)]] = True
        return self[keep]

    def pixels(
        self, shift: int = 0, generator: torch.Generator | None = None
    ) -> torch.Tensor | None:
        """The observation frames in [0, 1] as the estimator reads them (None without); with
        ``shift``, each shifted by up to that many pixels (``random_shift``, drawn from
        ``generator``) while still uint8: the same values, less to copy."""
        if self.image is None:
            return None
        img = random_shift(self.image, shift, generator) if shift else self.image
        return img.float() / 255.0

    @classmethod
    def join(cls, parts: Sequence[EstimatorRecords]) -> EstimatorRecords:
        """The parts' records one after the other, episode indices as they are."""
        if not parts:
            raise ValueError("nothing to concatenate")
        for what in cls.OPTIONAL:
            if len({getattr(p, what) is None for p in parts}) > 1:
                raise ValueError(f"some records carry the {what} and some do not")
        return cls(
            *(
                None if getattr(parts[0], k) is None else torch.cat([getattr(p, k) for p in parts])
                for k in cls.FIELDS
            )
        )

    @classmethod
    def cat(cls, parts: Sequence[EstimatorRecords]) -> EstimatorRecords:
        """Records of several collections; episode indices are renumbered to stay distinct."""
        offset, renumbered = 0, []
        for p in parts:
            renumbered.append(replace(p, episode=p.episode + offset))
            offset += int(p.episode.max()) + 1 if len(p) else 0
        return cls.join(renumbered)

    def save(self, path: str | Path) -> Path:
        from safetensors.torch import save

        from dwamlib.utils.io import atomic_write_bytes

        tensors = {k: v.contiguous() for k in self.FIELDS if (v := getattr(self, k)) is not None}
        return atomic_write_bytes(path, save(tensors))

    @classmethod
    def load(cls, path: str | Path) -> EstimatorRecords:
        from safetensors.torch import load

        t = load(Path(path).read_bytes())
        missing = set(cls.FIELDS) - set(cls.OPTIONAL) - set(t)
        if missing:
            raise ValueError(f"{path} is not a file of estimator records (lacks {sorted(missing)})")
        return cls(*(t.get(k) for k in cls.FIELDS))


def frame_bytes(image: torch.Tensor) -> torch.Tensor:
    """Observation frames in [0, 1] as the records keep them: uint8 (``pixels`` undoes it)."""
    return (255 * image).round().to(torch.uint8)


def no_latents(cfg, n: int) -> torch.Tensor:
    """The condition latents of ``n`` records for an estimator without the latents' branch:
    their shape with no channels (N, 0, Fc, h, w), so such records join those of rollouts."""
    frames = cfg.condition_latent_frames if cfg.uses_flow else 1
    return torch.zeros(n, 0, frames, *cfg.latent_grid)


def from_batcher(batcher, items=None, *, batch: int = 64, progress: bool = True):
    """Estimator records of a training set's windows (``LatentBatcher``; by default its fixed
    windows, all of them; cached latents make this fast): the demonstrated states beside the
    on-policy ones, so a fit on few rollouts does not forget them. The batcher's configuration
    decides which inputs they carry (``aux_target_frame``, ``aux_target_pixels``). An estimator
    of the pixels alone (no latents' or frame branch) needs no VAE: its records come straight
    from the episodes, so any number of states is cheap (``items=
    batcher.stream.sampler.every_step(stride)``: every demonstrated state, not a few windows)."""
    from tqdm.auto import tqdm

    cfg = batcher.cfg
    if not cfg.aux_target_size:
        raise ValueError("the batcher's configuration has no auxiliary target (aux_target_size 0)")
    if items is None:
        items = batcher.stream.global_items(0, batcher.stream.per_epoch)
    if not len(items):
        raise ValueError("no windows to take records of (items is empty)")
    if not (cfg.aux_target_latents or cfg.aux_target_frame):
        return _pixel_records(batcher, items, batch, progress)
    parts = []
    for i in tqdm(range(0, len(items), batch), desc="dataset windows", disable=not progress):
        chunk = items[i : i + batch]
        x, *_ = batcher.inputs(chunk)
        parts.append(
            EstimatorRecords(
                x.cond_latents,
                x.frame,
                x.state,
                batcher.aux_targets(chunk).float(),
                torch.tensor([t * CONTROL_DT for _, t in chunk], dtype=torch.float32),
                torch.tensor([e for e, _ in chunk], dtype=torch.long),
                None if x.image is None else frame_bytes(x.image),
                _kinematics(cfg, x),
            )
        )
    return EstimatorRecords.join(parts)


def raw_kinematics(enc, features, interval_valid, acceleration_valid) -> torch.Tensor:
    """``kinematic_input`` of raw descriptors (B, K, 12) with their masks (B, K), standardised
    by the encoder's descriptor statistics as a query's are."""
    feats = enc.descriptor_stats.standardise(features, interval_valid, acceleration_valid)
    return kinematic_input(
        torch.as_tensor(feats, dtype=torch.float32),
        torch.as_tensor(np.asarray(interval_valid)),
        torch.as_tensor(np.asarray(acceleration_valid)),
    )


def _kinematics(cfg, x) -> torch.Tensor | None:
    """The kinematic input of ``WAMInputs`` x where ``cfg``'s estimator reads it, else None."""
    if not cfg.estimator_kinematics:
        return None
    return kinematic_input(x.features, x.interval_valid, x.acceleration_valid).cpu()


def _pixel_records(batcher, items, batch: int, progress: bool) -> EstimatorRecords:
    """``from_batcher`` for an estimator of the pixels alone: the episodes' frames and states,
    no VAE; the frames go into one preallocated uint8 tensor (tens of thousands of states fit in
    memory: each is (3 (1 + K), H', W') bytes, with no copy to join them)."""
    from tqdm.auto import tqdm

    from dwamlib.dataset import make_batch

    cfg, enc = batcher.cfg, batcher.encoder()
    n, image, state, kin = len(items), None, [], []
    for i in tqdm(range(0, n, batch), desc="demonstrated states", disable=not progress):
        chunk = items[i : i + batch]
        b = make_batch(batcher.ds, chunk, batcher.batch_cfg)
        img = enc.frame_image(b["images"], b["past_rgb"], b.get("wrist"), b["flow_rgb"])
        if image is None:
            image = torch.empty((n, *img.shape[1:]), dtype=torch.uint8)
        image[i : i + len(chunk)] = frame_bytes(img)
        state.append(torch.from_numpy(batcher.state_norm.normalise(b["state"])).float())
        if cfg.estimator_kinematics:
            iv, av = b["interval_valid"], b["acceleration_valid"]
            kin.append(raw_kinematics(enc, b["features"], iv, av))
    return EstimatorRecords(
        no_latents(cfg, n),
        None,
        torch.cat(state),
        batcher.aux_targets(items).float(),
        torch.tensor([t * CONTROL_DT for _, t in items], dtype=torch.float32),
        torch.tensor([e for e, _ in items], dtype=torch.long),
        image,
        torch.cat(kin) if kin else None,
    )


def collect(
    policy,
    tasks: Sequence[str],
    seeds: Sequence[int],
    *,
    norm: Normalizer | None = None,
    max_seconds: float = 8.0,
    visual_shift: str | None = None,
    progress: bool = True,
) -> tuple[EstimatorRecords, dict]:
    """Let a token ``policy`` drive ``tasks`` x ``seeds`` (synchronous protocol, held-out
    instructions) and keep every query's estimator inputs with the true target state
    (standardised with ``norm``, by default the policy's ``meta["aux_norm"]``): (the records,
    {"successes", "trials" and the estimate's errors as ``target_token_study`` reports them}).
    ``visual_shift="randomised"`` drives in randomised scenes (``dwamlib.sim.scene
    .random_style``): records that teach the estimator to ignore colours and lights."""
    from tqdm.auto import tqdm

    from dwamlib.eval.diagnostics import EstimateProbe, run_with_probe, target_norm_of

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
    frames = [i[1] for i in probe.inputs]
    images = [i[3] for i in probe.inputs]
    kins = [i[4] for i in probe.inputs]
    recs = EstimatorRecords(
        torch.stack([i[0] for i in probe.inputs]),
        None if frames[0] is None else torch.stack(frames),
        torch.stack([i[2] for i in probe.inputs]),
        torch.from_numpy(np.stack([r[1] for r in probe.rows])).float(),
        torch.tensor([r[0] for r in probe.rows], dtype=torch.float32),
        torch.tensor(episode, dtype=torch.long),
        None if images[0] is None else torch.stack(images),
        None if kins[0] is None else torch.stack(kins),
    )
    return recs, {"successes": wins, "trials": trials, **probe.errors()}


def first_queries(
    policy,
    tasks: Sequence[str],
    seeds: Sequence[int],
    *,
    norm: Normalizer | None = None,
    progress: bool = True,
) -> EstimatorRecords:
    """The records of each rollout's first query alone (``collect``'s, one per task and seed),
    each rollout ended right after it. The arm holds its start pose until then
    (``Policy.hold_start``), so that state is every policy's and every demonstration's that
    held as long (``first_query_items`` reads the same from a dataset): records no policy's
    drift can make stale, at about 3 a second on 2 cores against a whole rollout's 10 s. The
    first query's velocity is what most of the estimate's lost grasps come from (the token
    study's ``velocity_first``; the lever log's L30q)."""
    recs, _ = collect(
        policy,
        tasks,
        seeds,
        norm=norm,
        max_seconds=policy.hold_start + CONTROL_DT,
        progress=progress,
    )
    if len(recs) != len(tasks) * len(seeds):  # one query each, or the clock is not the protocol's
        raise RuntimeError(f"{len(recs)} first queries from {len(tasks) * len(seeds)} rollouts")
    return recs


def first_query_items(dataset, hold_start: float | None = None) -> list[tuple[int, int]]:
    """(episode, step) of each of ``dataset``'s episodes' first query: the step its start hold
    ends (the manifest's ``hold_start``, 0 without one), for ``from_batcher``. A demonstration
    holds as a policy does, so these are the states ``first_queries`` records on new seeds for a
    policy that holds as long; with ``hold_start`` (a policy's), a dataset that holds otherwise
    is refused."""
    hz = float(dataset.manifest.get("control_hz", 1.0 / CONTROL_DT))
    if not np.isclose(hz * CONTROL_DT, 1.0):
        raise ValueError(f"{dataset.root} runs at {hz} Hz, the policies at {1 / CONTROL_DT:g} Hz")
    held = float(dataset.manifest.get("hold_start") or 0.0)
    if hold_start is not None and not np.isclose(held, hold_start):
        raise ValueError(
            f"{dataset.root}'s demonstrations hold their start pose {held:g} s, the policy "
            f"{hold_start:g} s: their first queries are not the policy's"
        )
    step = int(round(held * hz))
    short = [e for e, n in enumerate(dataset.lengths()) if n <= step]
    if short:
        raise ValueError(f"{len(short)} episodes of {dataset.root} end before their first query")
    return [(e, step) for e in range(len(dataset))]


def collect_ticks(
    policy,
    tasks: Sequence[str],
    seeds: Sequence[int],
    *,
    stride: int = 2,
    norm: Normalizer | None = None,
    max_seconds: float = 8.0,
    progress: bool = True,
) -> tuple[EstimatorRecords, dict]:
    """As ``collect``, but the records are taken every ``stride`` ticks of each rollout from the
    start hold's end on, not at the policy's queries alone (one in 16 ticks in the synchronous
    protocol): about 16 / ``stride`` times the on-policy states from the same rollouts, each the
    frames, state and truth the estimator would have had were the policy queried at that tick.
    For an estimator of the pixels alone (``aux_target_latents`` and ``aux_target_frame`` off:
    no VAE runs for the records); the policy drives exactly as in ``collect``."""
    from tqdm.auto import tqdm

    from dwamlib.deploy.core import hold_ticks
    from dwamlib.eval.diagnostics import _sync_episode, target_norm_of
    from dwamlib.fr3 import relative_target

    cfg = policy.cfg
    if not cfg.target_token:
        raise ValueError("the policy has no target-estimate token (aux_target_mode 'token')")
    if cfg.aux_target_latents or cfg.aux_target_frame:
        raise ValueError(
            "records at every tick are for an estimator of the pixels alone "
            "(aux_target_latents and aux_target_frame off): use collect()"
        )
    if not (isinstance(stride, int) and stride >= 1):
        raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
    norm = norm or target_norm_of(policy)
    hold, enc = hold_ticks(policy, CONTROL_DT, None), policy.encoder
    images, states, truth, times, episode, kins = [], [], [], [], [], []
    wins = trials = 0

    new_history, episode_env = policy.new_history, {}

    def recording_history():  # the episode's history: it records the frames it is pushed
        history = new_history()
        push = history.push

        def recorded(frame, timestamp):
            push(frame, timestamp)
            tick, env = len(history) - 1, episode_env["env"]
            if tick >= hold and (tick - hold) % stride == 0:
                views = {c: frame if c == policy.camera else env.render(c) for c in policy.cameras}
                obs = history.observation()
                past = None if obs.past_rgb is None else obs.past_rgb[None]
                img = enc.frame_image(
                    enc.views(views), past, enc.wrist_view(views), obs.flow_rgb[None]
                )
                images.append(frame_bytes(img[0]))
                if cfg.estimator_kinematics:
                    iv, av = obs.interval_valid[None], obs.acceleration_valid[None]
                    kins.append(raw_kinematics(enc, obs.features[None], iv, av)[0])
                states.append(policy.state_norm.normalise(env.state()[None])[0])
                truth.append(norm.normalise(relative_target(env.privileged_state())[None])[0])
                times.append(tick * CONTROL_DT)
                episode.append(episode_env["index"])

        history.push = recorded
        return history

    jobs = [(t, s) for t in tasks for s in seeds]
    own = vars(policy).get("new_history")  # an instance's own, if it had one
    policy.new_history = recording_history
    try:
        bar = tqdm(jobs, desc="estimator rollouts", disable=not progress)
        for i, (task, seed) in enumerate(bar):
            episode_env["index"] = i
            res, _ = _sync_episode(
                policy, task, seed, max_seconds, on_env=lambda e: episode_env.update(env=e)
            )
            wins, trials = wins + bool(res["success"]), trials + 1
    finally:
        if own is None:
            del policy.new_history  # the class's method again
        else:
            policy.new_history = own
    if not images:
        raise ValueError(
            f"no records: every rollout ended before the start hold's {hold} ticks were over"
        )
    recs = EstimatorRecords(
        no_latents(cfg, len(images)),
        None,
        torch.from_numpy(np.stack(states)).float(),
        torch.from_numpy(np.stack(truth)).float(),
        torch.tensor(times, dtype=torch.float32),
        torch.tensor(episode, dtype=torch.long),
        torch.stack(images),
        torch.stack(kins) if kins else None,
    )
    return recs, {"successes": wins, "trials": trials}


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """Each image (B, C, H, W; uint8 or float) shifted by up to ``pad`` pixels (edge-padded,
    then cropped; ``shift_crop``)."""
    off = torch.randint(0, 2 * pad + 1, (images.shape[0], 2), generator=generator)
    return shift_crop(images, off[:, 0], off[:, 1], pad)


def held_out_episodes(episode: torch.Tensor, share: float, generator: torch.Generator):
    """A mask (N,) over records tagged by ``episode`` (N,) that holds out a random ``share`` of
    the episodes whole (drawn from ``generator``): a held-out split by episode."""
    episodes = torch.unique(episode)
    order = episodes[torch.randperm(len(episodes), generator=generator)]
    return torch.isin(episode, order[: int(round(share * len(episodes)))])


def _residuals(est, recs: EstimatorRecords, idx: torch.Tensor, batch: int = 256) -> torch.Tensor:
    """The estimate minus the truth, (len(idx), 6) standardised, over the records ``idx``
    (indexed a batch at a time: the records are not copied)."""
    with torch.no_grad():
        err = [
            est(r.cond, r.frame, r.state, r.pixels(), r.kinematics) - r.truth
            for r in (recs[idx[i : i + batch]] for i in range(0, len(idx), batch))
        ]
    return torch.cat(err) if err else recs.truth[:0]


def _mse(est, recs: EstimatorRecords, idx: torch.Tensor, batch: int = 256) -> float:
    """The estimate's mean squared error over the records ``idx``."""
    err = _residuals(est, recs, idx, batch)
    return float(err.pow(2).mean(-1).mean()) if len(err) else float("nan")


def record_errors(policy, recs: EstimatorRecords, batch: int = 256) -> dict:
    """The token ``policy``'s estimate against the truth of ``recs`` (read as its estimator
    reads them, ``for_estimator``), in physical units: the mean distance of the position (cm)
    and of the velocity (cm/s), and each velocity axis's root mean square (cm/s), the
    standardisation undone with the policy's ``meta["aux_norm"]``."""
    from dwamlib.eval.diagnostics import target_norm_of

    est = policy.model.action.target_estimator
    if est is None:
        raise ValueError("the policy has no target-estimate token (aux_target_mode 'token')")
    if not len(recs):
        raise ValueError("no records to score the estimate on")
    recs, std = recs.for_estimator(policy.cfg), torch.as_tensor(target_norm_of(policy).std)
    was = est.training
    est.eval()
    err = _residuals(est, recs, torch.arange(len(recs)), batch)
    est.train(was)
    err = err.double() * std.double() * 100.0  # cm and cm/s
    return {
        "records": len(recs),
        "position_cm": float(err[:, :3].norm(dim=1).mean()),
        "velocity_cm_s": float(err[:, 3:].norm(dim=1).mean()),
        "velocity_rms_cm_s": err[:, 3:].pow(2).mean(0).sqrt().tolist(),
    }


def fit(policy, records: EstimatorRecords, **kw) -> dict:
    """Train the token ``policy``'s estimator alone on ``records`` (``fit_target_estimator``
    and its keywords: ``steps``, ``batch``, ``lr``, ``held_out``, ``seed``, ``shift``,
    ``jitter``, ``only``, ``progress``); the policy is changed in place."""
    est = policy.model.action.target_estimator
    if est is None:
        raise ValueError("the policy has no target-estimate token (aux_target_mode 'token')")
    return fit_target_estimator(est, records, **kw)


def fit_target_estimator(
    est,
    records: EstimatorRecords,
    *,
    steps: int = 1500,
    batch: int = 64,
    lr: float = 1e-3,
    held_out: float = 0.1,
    seed: int = 0,
    shift: int = 4,
    jitter: float = 0.0,
    only: str | None = None,
    progress: bool = True,
) -> dict:
    """Train a ``TargetEstimator`` (a policy's, ``fit``, or one on its own: a probe's) with
    AdamW on the MSE to the standardised truth of ``records``, keeping the episodes of a
    ``held_out`` share aside. Records with images are augmented by random shifts of up to
    ``shift`` pixels (the target and the grip point move together in the frame) and, with
    ``jitter``, by ``colour_jitter`` of that strength (one draw for a sample's frames: a lever
    against the scenes' lights and colours, issue 15). With ``only`` (a key of
    ``ESTIMATOR_BRANCHES``) that branch alone is trained, the others kept as they are: a new
    branch then learns what the fitted ones leave over. Returns
    {"train_mse": [before, after], "held_out_mse": [before, after], "losses"}."""
    from tqdm.auto import tqdm

    if not len(records):
        raise ValueError("no records to fit the estimator on")
    params = list(est.parameters())
    if only is not None:
        if only not in ESTIMATOR_BRANCHES:
            raise ValueError(f"only must be one of {sorted(ESTIMATOR_BRANCHES)}, got {only!r}")
        prefix = ESTIMATOR_BRANCHES[only]
        params = [p for n, p in est.named_parameters() if n.startswith(prefix)]
        if not params:
            raise ValueError(f"the estimator has no {only} branch to train")
    g = torch.Generator().manual_seed(seed)
    val_mask = held_out_episodes(records.episode, held_out, g)
    train, val = torch.nonzero(~val_mask)[:, 0], torch.nonzero(val_mask)[:, 0]
    before = (_mse(est, records, train), _mse(est, records, val))
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    losses = []
    est.train()
    for _ in tqdm(range(steps), desc="estimator", disable=not progress):
        idx = torch.randint(len(train), (min(batch, len(train)),), generator=g)
        r = records[train[idx]]
        image = r.pixels(shift, g)
        if image is not None and jitter:
            image = colour_jitter(image, jitter, g)
        loss = (est(r.cond, r.frame, r.state, image, r.kinematics) - r.truth).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    est.eval()
    return {
        "train_mse": [before[0], _mse(est, records, train)],
        "held_out_mse": [before[1], _mse(est, records, val)],
        "losses": losses,
    }


# the estimator's branches by name, as the prefixes of their parameters (``fit(only=...)``)
ESTIMATOR_BRANCHES = {"latents": "net.", "frame": "frame_", "pixels": "pixel_", "wrist": "wrist_"}
check_names("train.estimator.ESTIMATOR_BRANCHES", ESTIMATOR_BRANCHES, ESTIMATOR_BRANCH_NAMES)

# the fields that shape a target estimator (its branches and their input); grow switches them,
# a transplant carries them from the donor
ESTIMATOR_FIELDS = (
    "aux_target_frame",
    "aux_target_pixels",
    "aux_target_past",
    "aux_target_state",
    "aux_target_latents",
    "aux_target_image_size",
    "aux_target_wrist",
)
ESTIMATOR_PREFIX = "action.target_estimator."


def grow(policy, seed: int = 0, **fields):
    """``policy`` with its estimator grown by the branches ``fields`` switch on
    (``aux_target_frame``, ``aux_target_pixels``, with the latter ``aux_target_past``): the same
    weights, the new branches zero-started, so it acts exactly as before until ``fit`` trains
    them. ``aux_target_state=False`` takes the robot state away from the frame and pixel
    branches: their heads restart (silent: the estimate is the condition latents' branch alone
    until ``fit`` trains them). ``aux_target_latents=False`` / ``aux_target_frame=False`` drop
    those branches (the estimate then changes: ``fit`` it). ``aux_target_image_size=(H, W)``
    gives the pixel branch a head view of that size: a new branch, zero-started (its
    convolutions do not fit the old frame), and the cameras render at it
    (``Policy.image_size``). ``aux_target_wrist`` adds a zero-started branch on the wrist
    camera's frame beside the pixel branch (the cameras then include the wrist). The new
    branches' weights are drawn from ``seed`` (the global generator untouched): the same call
    grows the same policy."""
    from dataclasses import replace

    from dwamlib.model import DynamicWAM

    bad = sorted(set(fields) - set(ESTIMATOR_FIELDS))
    if bad:
        raise ValueError(f"{bad} are not estimator branches {ESTIMATOR_FIELDS}")
    if fields.get("aux_target_past") and policy.cfg.aux_target_pixels:
        raise ValueError(
            "the policy's pixel branch reads the current frame alone; the past frames need a new "
            "branch: grow a policy without aux_target_pixels"
        )
    for what in ("aux_target_state", "aux_target_latents"):
        if fields.get(what, False) and not getattr(policy.cfg, what):
            raise ValueError(f"{what}: the estimator cannot be given it back (train anew)")
    cfg = replace(policy.cfg, **fields)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = DynamicWAM(cfg)
    state = policy.model.state_dict()
    skip = []  # weights not to load
    if policy.cfg.aux_target_state and not cfg.aux_target_state:  # heads that read the state
        skip += ["frame_mlp.", "pixel_mlp.", "wrist_mlp."]
    if cfg.estimator_frame_size != policy.cfg.estimator_frame_size:  # new pixel branches
        skip += ["pixel_", "wrist_"]
    # branches switched off: their weights go
    skip += [
        b
        for b, on in (("net.", cfg.aux_target_latents), ("frame_", cfg.aux_target_frame))
        if not on
    ]
    skip = tuple(f"{ESTIMATOR_PREFIX}{b}" for b in skip)
    state = {k: v for k, v in state.items() if not (skip and k.startswith(skip))}
    missing, unexpected = model.load_state_dict(state, strict=False)
    new = tuple(f"{ESTIMATOR_PREFIX}{b}_" for b in ("frame", "pixel", "wrist"))
    if unexpected or any(not k.startswith(new) for k in missing):
        raise ValueError(f"the policy does not fit {fields}: {missing} {unexpected}")
    return policy.with_model(model)


def transplant_estimator(policy, donor):
    """``policy``'s action expert, video expert and settings with ``donor``'s target estimator
    (its branches, ``ESTIMATOR_FIELDS``, and weights): which estimator feeds which action expert
    is then a factor of its own (e.g. a 128 px pixel branch fitted on one policy's rollouts
    driving a better action expert). Both must be token policies of one variant with the same
    state and target normalisation (``train --keep-norm`` keeps them along a chain), or the
    donor's estimate would read in other units; anything else is refused, naming what differs.
    ``policy`` is untouched; the new policy's meta says where its estimator came from."""
    from dwamlib.model import DynamicWAM

    for who, p in (("policy", policy), ("donor", donor)):
        if not p.cfg.target_token:
            raise ValueError(f"transplant_estimator: the {who} is not a token policy")
    a, b = policy.cfg, donor.cfg
    shape = ("variant", "history_count", "condition_latent_frames", "latent_grid", "state_size")
    differ = [f for f in shape if getattr(a, f) != getattr(b, f)]
    if policy.state_norm.to_dict() != donor.state_norm.to_dict():
        differ.append("state_norm")
    if "aux_norm" not in policy.meta or policy.meta["aux_norm"] != donor.meta.get("aux_norm"):
        differ.append("aux_norm (meta)")
    if differ:
        raise ValueError(f"transplant_estimator: the policy and the donor differ in {differ}")
    cfg = replace(a, **{f: getattr(b, f) for f in ESTIMATOR_FIELDS})
    if cfg.estimate_shifts and not cfg.aux_target_pixels:
        cfg = replace(cfg, estimate_shifts=0)  # a sampler setting the new estimator cannot take
    with torch.random.fork_rng(devices=[]):  # every weight is loaded below: the draw is moot
        model = DynamicWAM(cfg)
    own, theirs = policy.model.state_dict(), donor.model.state_dict()
    state = {k: v for k, v in own.items() if not k.startswith(ESTIMATOR_PREFIX)}
    state |= {k: v for k, v in theirs.items() if k.startswith(ESTIMATOR_PREFIX)}
    model.load_state_dict(state)  # strict: every weight from one of the two
    new = policy.with_model(model)
    for k in ("estimator_from", "estimator_round"):  # the estimator's history is the donor's
        new.meta.pop(k, None)
        if k in donor.meta:
            new.meta[k] = donor.meta[k]
    new.meta["estimator_transplanted_from"] = donor.source or "in memory"
    return new


def restart_pixel_branch(policy, seed: int = 0):
    """``policy`` (changed in place and returned) with its estimator's pixel branch drawn anew
    from ``seed``, its head zero-started (silent until ``fit`` trains it): the control for a
    branch grown on another view (``grow(aux_target_image_size=...)``), trained from zero on the
    same data and steps. The draw forks the global generator: the caller's stream of random
    numbers is the same whether or not it restarts a branch."""
    from dwamlib.model.dynamicwam import TargetEstimator

    est = policy.model.action.target_estimator
    if est is None or est.pixel_net is None:
        raise ValueError("the policy's estimator has no pixel branch (aux_target_pixels)")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        fresh = TargetEstimator(policy.cfg)
    est.pixel_net.load_state_dict(fresh.pixel_net.state_dict())
    est.pixel_mlp.load_state_dict(fresh.pixel_mlp.state_dict())
    return policy
