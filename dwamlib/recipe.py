"""``python -m dwamlib train --recipe competent``: the competent DynamicWAM from an empty checkout.

A recipe is typed data (``Recipe``) in a registry (``RECIPES``), like the model presets: what the
lever study (``docs/levers.md``) showed helps, and nothing it showed does not. ``run_recipe``
carries it out step by step, each step in a folder of its own under ``out`` and skipped once its
``done.json`` exists (a step cut short resumes: collection skips recorded episodes, training
resumes from its last checkpoint, an estimator round from its saved rollouts)::

    out/demos                  demonstrations that hold their start pose (collect --hold-start)
    out/vae, out/teacher       Stage 0a / 0b (``base="train"``), or the shipped ones' record
    out/distill                Stage 1: the compact video expert distilled from the teacher
    out/<variant>/stage2       Stage 2: action expert, kinematic tokens, estimator; video frozen
    out/<variant>/stage3       Stage 3: joint, the long schedule, a moving average of the weights
    out/<variant>/estimator    the target estimator: fitted on the demonstrations, then on rounds
                               of the policy's own rollouts (DAgger for the estimator alone)
    out/<variant>/select       the inference settings chosen on validation seeds
    out/<variant>/policy       the product: weights + the chosen ``InferenceConfig``
    out/full_past/...          the past-frame extension: full's Stage-3 weights with an
                               estimator of the raw past head frames, fitted and selected alike
    out/log.jsonl              one line per finished step with its wall time

Motion reaches a variant only through its own channels (paper "History-Flow Conditioning" and
"Kinematic Tokens"): the flow renderings through the frozen VAE, the descriptors through the
kinematic tokens, and the target estimator reads the same and nothing else
(``ModelConfig.estimator`` "motion"): no raw past frame reaches any variant but the rgb_history
control, whose channel they are. The target estimator and its token are a deviation from the
paper (the lever study's; ``docs/levers.md``): the action expert reads where the estimator puts
the target, trained with the true target in its token (teacher forcing).

The extension ``full_past`` (``EXTENSIONS``) is the row that shows what motion from outside the
paper's channels adds: the full variant's action and video experts as trained, their estimator
replaced by one that reads the current frame and the K raw past head frames (the lever study's
L18 estimator), fitted and selected as the variants' are.

``Recipe.quick()`` is the same code path at toy size (the tests run it end to end).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from dwamlib.choices import RECIPE_NAMES, check_names
from dwamlib.dataset import CollectConfig, DemoDataset, collect, derive_motion
from dwamlib.dataset.collect import link_dataset
from dwamlib.model.config import DEFAULT_PRESET, VARIANTS
from dwamlib.model.dynamicwam import DynamicWAM
from dwamlib.motion import MotionConfig
from dwamlib.policy import InferenceConfig, Policy
from dwamlib.rollout import VALIDATION_SEED_OFFSET, EvalConfig, estimator_rollouts, evaluate
from dwamlib.sim import TASKS
from dwamlib.train import stages
from dwamlib.train.data import LatentBatcher
from dwamlib.train.estimator import (
    ESTIMATOR_SEED_OFFSET,
    EstimatorRecords,
    fit,
    from_batcher,
)
from dwamlib.train.pipeline import default_fixed_scale, sweep_settings, trainable_preset
from dwamlib.train.trainer import TrainConfig
from dwamlib.utils.io import atomic_write_json

REPO = Path(__file__).resolve().parents[1]
LEVEL1 = ("line_car", "line_tennis", "line_cube", "line_rat")  # the quick size's tasks
SHIPPED_VAE, SHIPPED_TEACHER = REPO / "data" / "vae", REPO / "data" / "teacher"
# the extensions beside the variants: name -> (the variant whose Stage-3 weights it starts from,
# what its estimator reads, ``ModelConfig.estimator``)
EXTENSIONS = {"full_past": ("full", "past")}


def _train(steps: int, lr: float, batch: int = 16, ema: float = 0.0, **kw) -> TrainConfig:
    return TrainConfig(
        steps=steps,
        batch_size=batch,
        lr=lr,
        warmup=max(1, steps // 20),
        ckpt_every=max(1, steps // 8),
        log_every=max(1, min(50, steps // 4)),
        ema_decay=ema,
        **kw,
    )


@dataclass(frozen=True)
class DemoRecipe:
    """The demonstrations: the scripted expert on every task, holding its start pose first as
    the policy will (a policy that watches before its first query needs demonstrations that
    do: the lever log's hold200, 8.8 -> 25.8 % and then the base of every competent row)."""

    episodes: int = 200  # per task
    hold_start: float = 0.4  # s
    seed_offset: int = 50_000  # apart from the evaluation's (10000..) and validation's (11000..)
    tasks: tuple[str, ...] = ()  # () : all twelve (with a source: the suite's tasks it holds)
    # a dwamlib dataset to train on instead of collecting (``import-lerobot``'s, for example):
    # its episodes are linked in; the estimator rounds and the selection still roll out in the
    # simulator, on the suite's tasks it holds
    source: str | None = None

    def __post_init__(self):
        if not (isinstance(self.episodes, int) and self.episodes >= 1):
            raise ValueError(f"DemoRecipe.episodes must be an integer >= 1, got {self.episodes!r}")
        if not (self.hold_start >= 0):
            raise ValueError(f"DemoRecipe.hold_start must be >= 0 s, got {self.hold_start!r}")


@dataclass(frozen=True)
class EstimatorRecipe:
    """The target estimator's fit: first on the demonstrations' training windows, then
    ``rounds`` times on the policy's own rollouts (``seeds`` new seeds per task, their
    simulator truth at every query) with everything before. One round helped, more did not
    (the lever log: L21e +10, L21e2 / L21e3 level or lower)."""

    prefit_steps: int = 3000
    rounds: int = 1
    seeds: int = 40  # per task and round
    fit_steps: int = 3000
    batch: int = 64
    lr: float = 1e-3
    shift_px: int = 4  # the fit's random shift of the frames (DrQ), pixels
    max_seconds: float = 8.0  # rollout length

    def __post_init__(self):
        for name in ("prefit_steps", "seeds", "fit_steps", "batch"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"EstimatorRecipe.{name} must be an integer >= 1, got {v!r}")
        if not (isinstance(self.rounds, int) and self.rounds >= 0):
            raise ValueError(f"EstimatorRecipe.rounds must be an integer >= 0, got {self.rounds!r}")


@dataclass(frozen=True)
class SelectionRecipe:
    """The inference settings, chosen on validation seeds (``VALIDATION_SEED_OFFSET``), never on
    the test seeds the tables are reported on: each candidate initial-noise scale is evaluated
    on ``trials`` seeds per task and the one with the most successes kept (ties: the first)."""

    noise_scales: tuple[float, ...] = (1.0, 0.5)
    trials: int = 5  # per task
    max_seconds: float = 8.0

    def __post_init__(self):
        if not self.noise_scales or any(not (0 <= s <= 1) for s in self.noise_scales):
            raise ValueError(
                f"SelectionRecipe.noise_scales must be scales in [0, 1], got {self.noise_scales!r}"
            )
        if not (isinstance(self.trials, int) and self.trials >= 1):
            raise ValueError(f"SelectionRecipe.trials must be an integer >= 1, got {self.trials!r}")


@dataclass(frozen=True)
class SweepRecipe:
    """The motion sweep (paper: history length K, stride Delta, rendering scale): the full
    variant once per setting, from its Stage-3 weights, ``steps`` more Stage-3 steps on the same
    demonstrations with the history recomputed under the setting (another K converts the
    weights, ``stages.convert_history``), its estimator fitted on them alone, the full variant's
    chosen inference settings (the lever log's sweep: every setting level with the base)."""

    steps: int = 2500
    prefit_steps: int = 3000

    def __post_init__(self):
        for name in ("steps", "prefit_steps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"SweepRecipe.{name} must be an integer >= 1, got {v!r}")


@dataclass(frozen=True)
class Recipe:
    """Everything that builds a policy of each variant, with the lever study's values."""

    name: str
    about: str
    demos: DemoRecipe = DemoRecipe()
    # "shipped": the VAE and teacher in data/ (Stages 0a / 0b skipped); "train": trained here
    base: str = "shipped"
    vae: TrainConfig = field(default_factory=lambda: _train(600, 2e-3))
    teacher: TrainConfig = field(default_factory=lambda: _train(600, 1e-3))
    distill: TrainConfig = field(default_factory=lambda: _train(600, 1e-3))
    pca_windows: int = 512
    pca_components: int = 32
    stage2: TrainConfig = field(default_factory=lambda: _train(3000, 1e-3))
    # the long joint stage: more Stage-3 steps were the lever log's largest gain after the
    # estimator (L20c, L29, L30: up to 17,500 steps beyond L18's, then level); 9,000 here keeps
    # each variant near 1.7 h on 2 cores, four variants within the 8 h budget; a moving average
    # of the weights is sampled (L24: level, kept: it costs nothing); video LR a fifth
    stage3: TrainConfig = field(default_factory=lambda: _train(9000, 3e-4, ema=0.999))
    lambda_anneal_steps: int = 450  # lambda_v 0.01 -> 0.001 (paper: 2,000 of 40,000 steps)
    video_lr_ratio: float = 0.2
    # the token reads the true target + N(0, teacher_noise^2) (standardised) while the action
    # expert trains (L21: 0.02 level with 0.1; the estimator is fitted on its own afterwards)
    teacher_noise: float = 0.02
    windows_per_episode: int = 4  # fixed windows: the latent cache is complete after one epoch
    estimator: EstimatorRecipe = EstimatorRecipe()
    selection: SelectionRecipe = SelectionRecipe()
    sweep: SweepRecipe = SweepRecipe()
    variants: tuple[str, ...] = ("full", "flow_only", "kinematic_only", "static")
    # built where their base variant is (``EXTENSIONS``)
    extensions: tuple[str, ...] = ("full_past",)
    preset: str = DEFAULT_PRESET
    workers: int | None = None  # collection and evaluation processes (None: all cores)

    def __post_init__(self):
        if self.base not in ("shipped", "train"):
            raise ValueError(f"Recipe.base must be 'shipped' or 'train', got {self.base!r}")
        bad = [v for v in self.variants if v not in VARIANTS + ("rgb_history",)]
        if bad or not self.variants:
            raise ValueError(f"Recipe.variants: unknown or none {bad}; variants: {VARIANTS}")
        bad = [e for e in self.extensions if e not in EXTENSIONS]
        if bad:
            raise ValueError(f"Recipe.extensions: unknown {bad}; extensions: {list(EXTENSIONS)}")
        if not (self.teacher_noise >= 0):
            raise ValueError(f"Recipe.teacher_noise must be a std >= 0, got {self.teacher_noise!r}")

    @classmethod
    def competent(cls, **overrides) -> Recipe:
        return cls(
            name="competent",
            about="the lever study's competent recipe with motion through the paper's channels",
            **overrides,
        )

    def quick(self) -> Recipe:
        """The same recipe at toy size: the same steps and code path, a few iterations each."""

        def t(steps, cfg: TrainConfig):
            return replace(cfg, steps=steps, batch_size=4, warmup=1, ckpt_every=steps, log_every=1)

        return replace(
            self,
            name=f"{self.name}-quick",
            demos=replace(self.demos, episodes=2, tasks=LEVEL1),
            vae=t(4, self.vae),
            teacher=t(2, self.teacher),
            distill=t(2, self.distill),
            pca_windows=8,
            pca_components=4,
            stage2=t(3, self.stage2),
            stage3=t(3, self.stage3),
            lambda_anneal_steps=1,
            windows_per_episode=2,
            estimator=replace(
                self.estimator, prefit_steps=2, seeds=1, fit_steps=2, batch=8, max_seconds=1.0
            ),  # fmt: skip
            selection=replace(self.selection, trials=1, max_seconds=1.0),
            sweep=replace(self.sweep, steps=2, prefit_steps=2),
            workers=1,
        )

    def tasks(self) -> list[str]:
        if self.demos.tasks:
            return list(self.demos.tasks)
        if self.demos.source is None:
            return list(TASKS)
        path = Path(self.demos.source) / "manifest.json"
        if not path.exists():
            raise FileNotFoundError(f"{path} not found: the recipe's source is no dwamlib dataset")
        held = {e["task"] for e in json.loads(path.read_text())["episodes"]}
        tasks = [t for t in TASKS if t in held]
        if not tasks:
            raise ValueError(
                f"{self.demos.source} holds none of the suite's tasks: the recipe's estimator "
                "rounds and selection roll out in the simulator on them"
            )
        return tasks

    def to_dict(self) -> dict:
        """The recipe as JSON data (without the progress switches, which change nothing)."""
        d = json.loads(json.dumps(asdict(self)))
        for v in d.values():
            if isinstance(v, dict):
                v.pop("progress", None)
        return d


RECIPES = {"competent": Recipe.competent}
check_names("train.recipe.RECIPES", RECIPES, RECIPE_NAMES)


def get_recipe(name: str, quick: bool = False) -> Recipe:
    """The registered recipe ``name`` (at toy size with ``quick``), refused by name."""
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; recipes: {sorted(RECIPES)}")
    recipe = RECIPES[name]()
    return recipe.quick() if quick else recipe


# ---------------------------------------------------------------------------------------------
# the steps
# ---------------------------------------------------------------------------------------------


class Steps:
    """Runs named steps once: a step whose ``<folder>/done.json`` exists is skipped; a finished
    one writes it (with its wall time and what it returned) and a line to ``out/log.jsonl``."""

    def __init__(self, out: Path, progress: bool = True):
        self.out, self.progress = out, progress

    def done(self, name: str) -> dict | None:
        path = self.out / name / "done.json"
        return json.loads(path.read_text()) if path.exists() else None

    def run(self, name: str, fn):
        if (have := self.done(name)) is not None:
            self.say(f"{name}: done ({have['seconds'] / 60:.1f} min), skipped")
            return have["result"]
        (self.out / name).mkdir(parents=True, exist_ok=True)
        self.say(f"{name}: ...")
        t0 = time.time()
        result = fn(self.out / name)
        entry = {"step": name, "seconds": round(time.time() - t0, 1), "result": result}
        entry["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
        atomic_write_json(self.out / name / "done.json", entry)
        with (self.out / "log.jsonl").open("a") as f:
            f.write(json.dumps(entry) + "\n")
        self.say(f"{name}: done in {entry['seconds'] / 60:.1f} min")
        return result

    def say(self, line: str) -> None:
        if self.progress:
            print(f"[recipe {time.strftime('%H:%M:%S')}] {line}", flush=True)


def model_config(recipe: Recipe, variant: str, history_count: int):
    """A variant's model: the preset with the target estimator, on the pixels of the
    current frame and the variant's own motion channels (no latents' branch, no robot state:
    on demonstrations the arm chases the target, a shortcut that fails once the policy drives)."""

    return trainable_preset(recipe.preset).config(
        history_count=history_count,
        variant=variant,
        estimator="motion",
    )


def _differ(old: dict, new: dict, prefix: str = "") -> list[str]:
    """The fields (dotted) that both recipes name and set differently, nested ones included."""
    out = []
    for k in old.keys() & new.keys():
        if isinstance(old[k], dict) and isinstance(new[k], dict):
            out += _differ(old[k], new[k], f"{prefix}{k}.")
        elif old[k] != new[k]:
            out.append(prefix + k)
    return out


def check_recipe_folder(recipe: Recipe, out: Path) -> None:
    """Record ``recipe`` in ``out/recipe.json``, or refuse a folder built with another: every
    field both know must agree (fields added to ``Recipe`` since are recorded, not refused)."""
    saved = out / "recipe.json"
    new = recipe.to_dict()
    if saved.exists():
        old = json.loads(saved.read_text())
        differ = sorted(_differ(old, new))
        if differ:
            raise ValueError(
                f"{out} was built with another recipe ({old.get('name')!r}; {differ} differ, see "
                f"{saved}): give a new --out, or the same recipe to resume"
            )
        new = _merged(old, new)
    atomic_write_json(saved, new)


def _merged(old: dict, new: dict) -> dict:
    """``old`` with ``new``'s fields added (nested ones too)."""
    out = dict(old)
    for k, v in new.items():
        out[k] = _merged(old[k], v) if isinstance(old.get(k), dict) and isinstance(v, dict) else v
    return out


def run_recipe(
    recipe: Recipe,
    out: str | Path,
    variants: tuple[str, ...] | None = None,
    progress: bool = True,
) -> dict[str, str]:
    """Carry ``recipe`` out into ``out`` (resumable; see the module docstring) for ``variants``
    (default: the recipe's); returns {variant: its policy folder}."""

    variants = tuple(variants or recipe.variants)
    bad = [v for v in variants if v not in VARIANTS + ("rgb_history",)]
    if bad:
        raise ValueError(f"unknown variants {bad}; variants: {VARIANTS}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    check_recipe_folder(recipe, out)
    for cfg in (recipe.vae, recipe.teacher, recipe.distill, recipe.stage2, recipe.stage3):
        cfg.progress = progress
    steps = Steps(out, progress)
    tasks = recipe.tasks()

    def demos(folder):
        d = recipe.demos
        if d.source is not None:
            return _scalars(link_dataset(d.source, folder))
        summary = collect(
            tasks,
            d.episodes,
            folder,
            cfg=CollectConfig(hold_start=d.hold_start),
            workers=recipe.workers,
            seed_offset=d.seed_offset,
            motion_cfg=MotionConfig(),
            progress=progress,
        )
        return _scalars(summary)

    steps.run("demos", demos)
    train = DemoDataset(out / "demos", "train")
    base = _base(recipe, steps, train, out)
    vae, video = base["vae"], base["video"]
    policies = {}
    for v in variants:
        policies[v] = str(_variant(recipe, steps, train, vae, video, v, tasks))
    for name in recipe.extensions:
        if EXTENSIONS[name][0] in variants:
            policies[name] = str(_extension(recipe, steps, train, name, tasks))
    atomic_write_json(out / "policies.json", policies)
    return policies


def _base(recipe: Recipe, steps: Steps, train, out: Path) -> dict:
    """The frozen VAE, the teacher (trained or shipped) and the distilled video expert."""

    preset = trainable_preset(recipe.preset)
    k = train.motion_cfg.history_count
    if recipe.base == "train":
        steps.run(
            "vae", lambda f: _final(stages.train_vae(train, f, recipe.vae, preset.config()), f)
        )
        vae = stages.load_vae(out / "vae")
    else:
        steps.run("vae", lambda f: {"shipped": str(SHIPPED_VAE)})
        vae = stages.load_vae(SHIPPED_VAE)
    batcher = LatentBatcher(train, vae, preset.config(history_count=k), seed=recipe.stage2.seed)
    if recipe.base == "train":
        steps.run(
            "teacher",
            lambda f: _final(
                stages.train_teacher(batcher, f, recipe.teacher, preset.teacher_config()), f
            ),
        )
        teacher = stages.load_video_expert(out / "teacher", "teacher.")
    else:
        steps.run("teacher", lambda f: {"shipped": str(SHIPPED_TEACHER)})
        teacher = stages.load_video_expert(SHIPPED_TEACHER, "teacher.")

    def distill(folder):
        stages.distill(
            batcher,
            teacher,
            folder,
            recipe.distill,
            components=recipe.pca_components,
            pca_windows=recipe.pca_windows,
        )
        return {"video_expert": str(folder / "final")}

    steps.run("distill", distill)
    return {"vae": vae, "video": stages.load_video_expert(out / "distill", "video.")}


def _final(_, folder: Path) -> dict:
    return {"checkpoint": str(folder / "final")}


def _variant(recipe: Recipe, steps: Steps, train, vae, video, variant: str, tasks) -> Path:
    """Stages 2 and 3, the estimator and the selection of one variant; its policy folder."""

    out = steps.out
    cfg = model_config(recipe, variant, train.motion_cfg.history_count)
    batcher = LatentBatcher(train, vae, cfg, **_fixed_windows(recipe, out))

    def stage(n, tcfg, init):
        return lambda folder: _train_stage(recipe, batcher, folder, n, tcfg, init(), variant)

    # the frozen VAE's latents of every fixed window, in batches, once (shared through the
    # cache by the variants of one history kind and by the sweep)
    steps.run(
        f"{variant}/latents", lambda f: {"encoded": batcher.precompute(progress=steps.progress)}
    )

    steps.run(
        f"{variant}/stage2",
        stage(2, recipe.stage2, lambda: stages.build_policy_model(cfg, video.state_dict(), None)),
    )
    steps.run(
        f"{variant}/stage3",
        stage(3, recipe.stage3, lambda: Policy.load(out / variant / "stage2" / "policy").model),
    )
    steps.run(f"{variant}/estimator", lambda f: _estimator(recipe, f, train, tasks))
    steps.run(f"{variant}/select", lambda f: _select(recipe, f, variant, tasks))
    return out / variant / "policy"


def _extension(recipe: Recipe, steps: Steps, train, name: str, tasks) -> Path:
    """An extension (``EXTENSIONS``): its base variant's Stage-3 policy with another estimator,
    zero-started, then the estimator's fit and the selection as a variant's; its policy
    folder."""
    base, reads = EXTENSIONS[name]
    out = steps.out

    def stage3(folder):
        src = Policy.load(out / base / "stage3" / "policy")
        swapped = swap_estimator(src, reads)
        swapped.meta.update(extension=name, stage3_of=base)
        swapped.save(folder / "policy")
        return {"policy": str(folder / "policy"), "from": base, "estimator": reads}

    steps.run(f"{name}/stage3", stage3)
    steps.run(f"{name}/estimator", lambda f: _estimator(recipe, f, train, tasks))
    steps.run(f"{name}/select", lambda f: _select(recipe, f, name, tasks))
    return out / name / "policy"


def swap_estimator(policy, reads: str):
    """``policy`` with a new, zero-started target estimator that reads ``reads``
    (``ModelConfig.estimator``), every other weight (the state token's input from it too)
    as it was: it acts as ``policy`` would with an estimate of zero until the estimator is
    fitted."""

    model = DynamicWAM(replace(policy.cfg, estimator=reads))
    prefix = "action.target_estimator."
    own = model.state_dict()
    kept = {k: v for k, v in policy.model.state_dict().items() if not k.startswith(prefix)}
    own.update(kept)
    model.load_state_dict(own, strict=True)
    return policy.with_model(model)


def _fixed_windows(recipe: Recipe, out: Path) -> dict:
    """The batcher settings of every training step: the recipe's fixed windows per episode,
    their latents cached in ``out/latent_cache`` (shared by the variants and the sweep)."""
    return dict(
        seed=recipe.stage2.seed,
        windows_per_episode=recipe.windows_per_episode,
        resample_windows=False,
        cache_dir=out / "latent_cache",
    )


def _train_stage(recipe: Recipe, batcher, folder: Path, n: int, tcfg, model, variant: str):
    """Stage ``n`` of ``model`` into ``folder`` (its policy holding the demonstrations' start
    pose first); the batcher's new latents go to its cache."""

    cached = len(batcher.latents)
    stages.train_policy(
        batcher,
        folder,
        tcfg,
        variant=variant,
        stage=n,
        model=model,
        lambda_anneal_steps=recipe.lambda_anneal_steps,
        video_lr_ratio=recipe.video_lr_ratio,
        lambda_estimate=0.0,  # the estimator is fitted on its own afterwards
        teacher_noise=recipe.teacher_noise,
    )
    if batcher.cache_path is not None and len(batcher.latents) > cached:
        batcher.save_cache()
    policy = Policy.load(folder / "policy").with_hold_start(recipe.demos.hold_start)
    policy.save(folder / "policy")
    logged = [h for h in policy.meta.get("history", []) if "loss" in h]
    last = logged[-1]["loss"] if logged else None
    return {"policy": str(folder / "policy"), "steps": tcfg.steps, "final_loss": last}


def _estimator(
    recipe: Recipe, folder: Path, train, tasks, *, prefit_steps=None, rounds=None
) -> dict:
    """Fit the estimator on the demonstrations' windows, then on rounds of own rollouts (the
    recipe's numbers unless ``prefit_steps`` or ``rounds`` say otherwise)."""

    e = recipe.estimator
    e = replace(
        e,
        prefit_steps=prefit_steps or e.prefit_steps,
        rounds=e.rounds if rounds is None else rounds,
    )
    src = folder.parent / "stage3" / "policy"
    prefit = folder / "prefit" / "policy"
    batcher = LatentBatcher.for_policy(
        train,
        Policy.load(src),
        seed=recipe.stage2.seed,
        windows_per_episode=recipe.windows_per_episode,
        resample_windows=False,
    )
    demo = from_batcher(batcher, progress=False)
    report = {"demo_records": len(demo)}
    if not (prefit / "meta.json").exists():
        policy = Policy.load(src)
        r = fit(policy, demo, steps=e.prefit_steps, batch=e.batch, lr=e.lr, shift_px=e.shift_px)
        policy.save(prefit, {"estimator_fit": _fit_report(r)})
    report["prefit"] = Policy.load(prefit).meta["estimator_fit"]
    current, rounds = prefit, []
    for i in range(e.rounds):
        rdir = folder / f"round{i}"
        if not (rdir / "policy" / "meta.json").exists():
            recs_path = rdir / "records.safetensors"
            policy = Policy.load(current)
            if recs_path.exists():
                stats = json.loads((rdir / "rollouts.json").read_text())
            else:
                first = ESTIMATOR_SEED_OFFSET + i * e.seeds
                recs, stats = estimator_rollouts(
                    policy, tasks, range(first, first + e.seeds), max_seconds=e.max_seconds
                )
                recs.save(recs_path)
                stats = {"successes": stats["successes"], "trials": stats["trials"], "seeds": first}
                atomic_write_json(rdir / "rollouts.json", stats)
            own = [EstimatorRecords.load(folder / f"round{j}" / "records.safetensors")
                   for j in range(i + 1)]  # fmt: skip
            records = EstimatorRecords.cat([r.for_estimator(policy.cfg) for r in (demo, *own)])
            torch.manual_seed(i)
            r = fit(policy, records, steps=e.fit_steps, batch=e.batch, lr=e.lr, shift_px=e.shift_px)
            policy.save(
                rdir / "policy", {"estimator_fit": _fit_report(r), "estimator_rollouts": stats}
            )
        meta = Policy.load(rdir / "policy").meta
        rounds.append({"rollouts": meta["estimator_rollouts"], "fit": meta["estimator_fit"]})
        current = rdir / "policy"
    report["rounds"] = rounds
    report["policy"] = str(current.relative_to(folder))  # the fitted policy, in this folder
    return report


def _fitted(estimator: Path) -> Path:
    """The policy an estimator step ended with (its report names it relative to its folder, so
    a recipe folder can move)."""
    named = Path(json.loads((estimator / "done.json").read_text())["result"]["policy"])
    inside = estimator / named
    return inside if (inside / "meta.json").exists() else named  # (older reports: as run)


def _fit_report(r: dict) -> dict:
    """The fit's MSE before and after, on its training and held-out records (None: no records
    were held out, as in a toy run with one episode per task)."""

    def finite(xs):
        return [x if math.isfinite(x) else None for x in xs]

    out = {"train_mse": finite(r["train_mse"]), "held_out_mse": finite(r["held_out_mse"])}
    if r.get("glitches"):  # records of a flung target, left out (GLITCH_STD)
        out["glitches"] = r["glitches"]
    return out


def _select(recipe: Recipe, folder: Path, variant: str, tasks) -> dict:
    """Each candidate noise scale on the validation seeds; the best one saved as the policy."""

    s = recipe.selection
    src = _fitted(folder.parent / "estimator")
    candidates = {}
    for scale in s.noise_scales:
        name = f"noise{scale:g}"
        inference = replace(
            Policy.load(src).inference, hold_start=recipe.demos.hold_start, action_noise_scale=scale
        )
        path = folder / "candidates" / name
        if not (path / "meta.json").exists():
            Policy.load(src).with_inference(inference).save(path)
        candidates[name] = (path, inference)
    rows = evaluate(
        {n: p for n, (p, _) in candidates.items()},
        tasks,
        s.trials,
        EvalConfig(max_seconds=s.max_seconds),
        out=folder / "trials.jsonl",
        workers=recipe.workers,
        seed_offset=VALIDATION_SEED_OFFSET,
        desc=f"select {variant}",
    )
    wins = {n: sum(bool(r["success"]) for r in rows if r["name"] == n) for n in candidates}
    best = max(candidates, key=lambda n: (wins[n], -list(candidates).index(n)))
    policy = Policy.load(candidates[best][0])
    policy.save(
        folder.parent / "policy",
        {"recipe": recipe.name, "selected_on": {"seeds": VALIDATION_SEED_OFFSET, "wins": wins}},
    )
    return {
        "wins": wins,
        "trials": s.trials * len(tasks),
        "seeds": [VALIDATION_SEED_OFFSET, VALIDATION_SEED_OFFSET + s.trials - 1],
        "chosen": asdict(candidates[best][1]),
    }


def reconstruction(recipe: Recipe, out: str | Path, windows: int = 32) -> dict:
    """Stage 1's reconstruction metrics (latent RMSE, pixel RMSE, PSNR, 10 sampling steps) of a
    recipe folder's distilled video expert on held-out windows of its demonstrations,
    computed once into ``out/distill/reconstruction.json``."""

    out = Path(out)
    path = out / "distill" / "reconstruction.json"
    if path.exists():
        return json.loads(path.read_text())
    train, val = DemoDataset(out / "demos", "train"), DemoDataset(out / "demos", "validation")
    ds = val if len(val) else train
    vae = stages.load_vae(out / "vae" if (out / "vae" / "final").exists() else SHIPPED_VAE)
    cfg = trainable_preset(recipe.preset).config(history_count=ds.motion_cfg.history_count)
    batcher = LatentBatcher(ds, vae, cfg)
    items = batcher.stream.global_items(0, min(windows, batcher.stream.per_epoch))
    video = stages.load_video_expert(out / "distill", "video.")
    metrics = stages.reconstruction_metrics(video, batcher, items)
    metrics["split"] = "validation" if len(val) else "train (no validation episodes)"
    atomic_write_json(path, metrics)
    return metrics


def _derive(recipe: Recipe, out: Path, root: Path, mcfg) -> dict:
    """The demonstrations linked into ``root/demos`` with their history under ``mcfg``."""

    summary = derive_motion(out / "demos", root / "demos", mcfg, workers=recipe.workers)
    return {"demos": str(root / "demos"), **_scalars(summary)}


def _scalars(d: dict) -> dict:
    return {k: v for k, v in d.items() if isinstance(v, (int, float, str))}


def run_sweep(
    recipe: Recipe, out: str | Path, settings: dict | None = None, progress: bool = True
) -> dict[str, str]:
    """The motion sweep of a recipe folder whose full variant is built (``SweepRecipe``): per
    setting of ``pipeline.sweep_settings`` (default: all of them around the demonstrations'),
    ``out/sweep/<setting>/demos`` (the episodes linked, the history recomputed), ``stage3``,
    ``estimator`` and ``policy``; the base setting is the full variant itself. Writes
    ``out/sweep/settings.json`` (``pipeline.load_sweep``); returns {setting: policy folder}."""

    out = Path(out)
    full = out / "full"
    if not (full / "policy" / "meta.json").exists():
        raise FileNotFoundError(f"{full / 'policy'} not found: build the full variant first")
    check_recipe_folder(recipe, out)
    recipe.sweep.__post_init__()
    steps = Steps(out, progress)
    base = DemoDataset(out / "demos", "train")
    if settings is None:
        settings = sweep_settings(base.motion_cfg, default_fixed_scale(base.descriptor_stats))
    inference = Policy.load(full / "policy").inference  # chosen on validation seeds
    tasks, index = recipe.tasks(), {}
    for name, mcfg in settings.items():
        root = out / "sweep" / name
        if mcfg == base.motion_cfg:
            index[name] = {
                "motion": mcfg.to_dict(),
                "data": out / "demos",
                "policy": full / "policy",
            }
            continue
        steps.run(f"sweep/{name}/derive", lambda f, m=mcfg, r=root: _derive(recipe, out, r, m))
        ds = DemoDataset(root / "demos", "train")

        def stage3(folder, ds=ds, mcfg=mcfg):
            init = Policy.load(full / "stage3" / "policy")
            model = init.model
            if mcfg.history_count != init.cfg.history_count:
                model = stages.convert_history(model, mcfg.history_count)
            policy = init.with_model(model, mcfg)
            batcher = LatentBatcher.for_policy(ds, policy, **_fixed_windows(recipe, out))
            batcher.descriptor_stats = ds.descriptor_stats  # the setting's own statistics
            tcfg = replace(
                recipe.stage3, steps=recipe.sweep.steps, warmup=1 + recipe.sweep.steps // 20
            )
            return _train_stage(recipe, batcher, folder, 3, tcfg, model, "full")

        steps.run(f"sweep/{name}/stage3", stage3)
        steps.run(
            f"sweep/{name}/estimator",
            lambda f, ds=ds: _estimator(
                recipe, f, ds, tasks, prefit_steps=recipe.sweep.prefit_steps, rounds=0
            ),
        )
        policy_dir = root / "policy"
        if not (policy_dir / "meta.json").exists():
            Policy.load(_fitted(root / "estimator")).with_inference(inference).save(
                policy_dir, {"recipe": recipe.name}
            )
        index[name] = {"motion": mcfg.to_dict(), "data": root / "demos", "policy": policy_dir}
    index = {n: {k: str(Path(v).resolve()) if k != "motion" else v for k, v in e.items()}
             for n, e in index.items()}  # fmt: skip
    atomic_write_json(out / "sweep" / "settings.json", index)
    return {n: e["policy"] for n, e in index.items()}


__all__ = [
    "RECIPES",
    "DemoRecipe",
    "EstimatorRecipe",
    "InferenceConfig",
    "Recipe",
    "SelectionRecipe",
    "SweepRecipe",
    "get_recipe",
    "model_config",
    "run_recipe",
    "reconstruction",
    "run_sweep",
]


def recipe_command(args) -> None:
    """``train --recipe NAME --out DIR [--variants ...] [--base ...] [--data DIR] [--quick]``;
    ``--data``: the recipe's demonstrations from that dataset (e.g. an imported LeRobot one)."""
    if args.stage is not None or args.pipeline or args.sweep:
        raise SystemExit("train --recipe runs every stage: drop --stage, --pipeline and --sweep")
    recipe = get_recipe(args.recipe, quick=args.quick)
    if args.data is not None:  # its demonstrations from this dataset instead of collecting
        recipe = replace(recipe, demos=replace(recipe.demos, source=str(Path(args.data))))
    if args.base is not None:
        recipe = replace(recipe, base=args.base)
    variants = None if args.variants is None else tuple(args.variants.split(","))
    try:
        policies = run_recipe(recipe, args.out, variants)
    except ValueError as e:
        raise SystemExit(f"train --recipe: {e}") from None
    for v, p in policies.items():
        print(f"{v:>15}: {p}")
