"""``dwamlib.policy.Policy``: raw observations in, actions in robot units out.

A policy bundles the trained predictor, the frozen VAE, the text encoder, the descriptor
statistics and the state/action normalisation; all of it travels in one checkpoint folder
(safetensors weights + JSON metadata, no pickle). Each query reads the streaming
``MotionHistory`` (which the control loop feeds with every head-camera frame), builds the
condition video, encodes it, and samples a 16-step chunk with cached inference.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from dwamlib.fr3 import DEFAULT_IMAGE_SIZE, HOME_Q, Q_MAX, Q_MIN
from dwamlib.model.card import check_hub_config, write_hub_files
from dwamlib.model.checkpoint import load_checkpoint, load_state_strict, save_checkpoint
from dwamlib.model.config import (
    CONTROL_VARIANTS,
    MOVED_SAMPLER_FIELDS,
    VARIANTS,
    ModelConfig,
    drop_retired,
)
from dwamlib.model.dynamicwam import DynamicWAM
from dwamlib.model.inputs import Normalizer, ObservationEncoder
from dwamlib.model.sampling import (
    SamplerConfig,
    action_field,
    draw_action_noise,
    predict,
    sample,
)
from dwamlib.model.text import TextEncoder
from dwamlib.model.vae import CausalVideoVAE
from dwamlib.motion import DescriptorStats, MotionConfig, MotionHistory, MotionObservation
from dwamlib.rtc.contract import RTCPrefix
from dwamlib.rtc.guidance import guided_denoise, hard_masked_denoise


@dataclass
class QueryTiming:
    """Milliseconds spent in each part of the last query."""

    motion: float = 0.0
    vae: float = 0.0
    text: float = 0.0
    denoise: float = 0.0
    total: float = 0.0


@dataclass
class Imagined:
    """A chunk and the future the video expert imagined while sampling it."""

    actions: np.ndarray  # (H, 8) in robot units
    frames: np.ndarray  # (F, H, W, 3) in [0, 1], decoded by the frozen VAE


def _check_observation(image, state, camera: str, size: tuple[int, int] | None = None) -> None:
    """Refuse what would silently give a wrong chunk: a non-uint8 or misshapen frame (a float
    image in [0, 1] would read as almost black) and a non-finite or misshapen state."""
    im = np.asarray(image)
    if im.dtype != np.uint8 or im.ndim != 3 or im.shape[2] != 3:
        lo, hi = (float(im.min()), float(im.max())) if im.size else (0.0, 0.0)
        raise ValueError(
            f"the {camera!r} image must be (H, W, 3) uint8 in 0..255, got {im.shape} {im.dtype} "
            f"in [{lo:g}, {hi:g}] (for a float image in [0, 1]: (image * 255).round()."
            "astype(np.uint8))"
        )
    if size is not None and im.shape[0] * size[1] != im.shape[1] * size[0]:
        raise ValueError(
            f"the {camera!r} image is {im.shape[0]}x{im.shape[1]}, the policy's cameras "
            f"{size[0]}x{size[1]}: another aspect would be stretched; crop it to "
            f"{size[0]}:{size[1]} first"
        )
    try:
        st = np.asarray(state, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(
            f"the state must be 8 numbers (7 joint positions in rad + gripper opening), got "
            f"{type(state).__name__} {str(state)[:60]}"
        ) from None
    if st.shape != (8,) or not np.isfinite(st).all():
        raise ValueError(
            f"the state must be 8 finite values (7 joint positions in rad + gripper opening), "
            f"got shape {st.shape} with {int((~np.isfinite(st)).sum())} non-finite"
        )
    far = np.nonzero((st[:7] < Q_MIN - STATE_MARGIN) | (st[:7] > Q_MAX + STATE_MARGIN))[0]
    if len(far):
        j = int(far[0])
        raise ValueError(
            f"the state's joint {j + 1} is {st[j]:g} rad, more than {STATE_MARGIN:g} rad outside "
            f"the FR3's range [{Q_MIN[j]:g}, {Q_MAX[j]:g}] (degrees instead of radians?)"
        )


# rad: how far a reported joint may lie outside the FR3's range before a query refuses it (a
# reading in degrees, or another robot's joints, lies far beyond it)
STATE_MARGIN = 1.0


def _check_motion(motion: MotionObservation, cfg: MotionConfig) -> None:
    """Refuse a motion history built under another K or stride than the policy's."""
    iv = np.asarray(motion.intervals)
    if iv.shape != (cfg.history_count, 2):
        raise ValueError(
            f"the motion history has intervals {iv.shape}, the policy K = {cfg.history_count}: "
            "build it with policy.new_history()"
        )
    lengths = set((iv[:, 1] - iv[:, 0]).tolist())
    if lengths != {cfg.policy_stride}:
        raise ValueError(
            f"the motion history's intervals span {sorted(lengths)} frames, the policy's stride "
            f"Delta = {cfg.policy_stride}: build it with policy.new_history()"
        )


class StartHold:
    """The start hold of a policy kept in its ``meta`` (DynamicWAM and reference policies)."""

    meta: dict

    @property
    def hold_start(self) -> float:
        """Seconds the policy first holds its start pose, watching the target move, before its
        first query (``meta["hold_start"]``, 0 by default): its motion history then exists at
        the first query, so the first chunk need not guess the target's velocity. Every
        executor honours it (``simulate_execution``, ``RealCore``)."""
        return float(self.meta.get("hold_start", 0.0))

    def with_hold_start(self, seconds: float):
        """This policy holding its start pose for ``seconds`` first (see ``hold_start``);
        changes it in place and returns it; a saved policy keeps the setting."""

        if isinstance(seconds, bool) or not (
            isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds >= 0
        ):
            raise ValueError(f"hold_start must be a finite time >= 0 s, got {seconds!r}")
        if seconds:
            self.meta["hold_start"] = float(seconds)
        else:
            self.meta.pop("hold_start", None)
        return self


@dataclass(frozen=True)
class InferenceConfig:
    """How a policy acts at run time, saved with its weights (``Policy.inference``): a shipped
    policy acts as it was measured, with no flag and no second folder. The start hold is the
    policy's (``StartHold``), the rest its sampler's (``SamplerConfig``, ``Policy.sampler``)."""

    # s the arm holds its start pose, watching the target, before the first query (the
    # demonstrations' own hold: a policy trained on them meets its first query there)
    hold_start: float = 0.0
    sampling_steps: int = 10  # Euler steps per chunk (the paper's 10)
    cached_video_steps: int = 2  # full video forwards at steps {0, 1}, then cached (paper)
    # the chunk's Euler path starts from N(0, scale^2) instead of N(0, 1): colder sampling
    action_noise_scale: float = 1.0

    def __post_init__(self):
        _ = self.sampler  # its settings are validated by SamplerConfig

    @property
    def sampler(self) -> SamplerConfig:
        return SamplerConfig(**{f: getattr(self, f) for f in self.sampler_fields()})

    @classmethod
    def sampler_fields(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(SamplerConfig))

    @classmethod
    def from_dict(cls, d: dict) -> InferenceConfig:
        """The settings of ``d`` (a recipe's ``select`` result); one saved before the lever
        study's retirement has its retired levers at their neutral value dropped, and the
        schedule's shift, which is the model's now (``ModelConfig.shift``)."""
        d = drop_retired(dict(d), "the inference settings")
        if "shift" in d and d.pop("shift") != ModelConfig.shift:
            raise ValueError("the inference settings shift the schedule: that is ModelConfig.shift")
        return cls(**d)


class Policy(StartHold):
    def __init__(
        self,
        model: DynamicWAM,
        vae: CausalVideoVAE,
        *,
        descriptor_stats: DescriptorStats,
        state_norm: Normalizer,
        action_norm: Normalizer,
        motion_cfg: MotionConfig = MotionConfig(),
        text_encoder: TextEncoder | None = None,
        camera: str = "head",
        meta: dict | None = None,
        sampler: SamplerConfig | None = None,
    ):
        self.model = model.eval()
        self.vae = vae.freeze()
        self.cfg = model.cfg
        self.descriptor_stats = descriptor_stats
        self.state_norm, self.action_norm = state_norm, action_norm
        self.motion_cfg = motion_cfg
        if motion_cfg.history_count != model.cfg.history_count:
            raise ValueError(
                f"the motion history has K = {motion_cfg.history_count} intervals, the model "
                f"K = {model.cfg.history_count}"
            )
        self.text = text_encoder or TextEncoder(max_tokens=model.cfg.text_tokens)
        if camera != self.cfg.views[0]:
            raise ValueError(
                f"the motion history's camera {camera!r} must be the head view of the model's "
                f"layout {self.cfg.views} (the history flow is rendered from the head camera)"
            )
        self.camera = camera  # the head camera: its frames feed the motion history
        self.meta = meta or {}
        self.source: str | None = None  # the folder it was loaded from (None: built in memory)
        # the one observation -> model-input path, shared with the training batches
        self.encoder = ObservationEncoder(
            self.cfg, self.vae, self.text, descriptor_stats, state_norm
        )
        self.timing = QueryTiming()
        self.sampler = sampler or SamplerConfig()  # how its chunks are sampled

    @classmethod
    def untrained(cls, cfg: ModelConfig | None = None, seed: int = 0, action_std: float = 0.02):
        """A randomly initialised policy whose actions stay near the FR3's home pose (its action
        normalisation is centred there). It exercises the runtime, the queue and the viewer
        before a trained checkpoint exists; it has no skill."""

        torch.manual_seed(seed)
        cfg = cfg or ModelConfig.tiny(variant="full")
        model = DynamicWAM(cfg)
        torch.nn.init.normal_(model.action.head.weight, std=0.1)  # zero-initialised for training
        mean = np.concatenate([HOME_Q, [1.0]])
        return cls(
            model,
            CausalVideoVAE(cfg.vae),
            descriptor_stats=DescriptorStats(np.zeros(12), np.ones(12)),
            state_norm=Normalizer(mean, np.full(8, 0.5)),
            action_norm=Normalizer(mean, np.full(8, action_std)),
            meta={"untrained": True, "seed": seed},
        )

    @classmethod
    def load_pretrained(
        cls, variant: str = "full", *, untrained_fallback: bool = True, seed: int = 0
    ) -> Policy:
        """The trained policy of ``variant``, found where the project puts one: the folder in
        ``$DWAM_POLICY``, then the shipped ``data/policies/<variant>``, then a recipe's build
        (``runs/competent/<variant>/policy``, ``runs/reproduce/runs/<variant>/policy``), each
        under the current folder, its parent (notebooks run in ``notebooks/``) and the repository.
        With none found, an untrained policy (``source`` None, ``meta["untrained"]``) or, with
        ``untrained_fallback=False``, FileNotFoundError naming the places looked at."""

        if variant not in VARIANTS + CONTROL_VARIANTS:  # a name, never a path
            raise ValueError(
                f"load_pretrained: unknown variant {variant!r}; variants: "
                f"{list(VARIANTS + CONTROL_VARIANTS)} (a folder: Policy.load(folder))"
            )
        tried = pretrained_candidates(variant)
        for folder in tried:
            if (folder / "weights.safetensors").exists():
                policy = cls.load(folder)
                policy.source = str(folder)
                return policy
        if not untrained_fallback:
            raise FileNotFoundError(
                f"no trained {variant!r} policy in any of {[str(t) for t in tried]}; build one "
                "with `python -m dwamlib train --recipe competent --out runs/competent` or set "
                "DWAM_POLICY"
            )
        return cls.untrained(ModelConfig.tiny(variant=variant), seed=seed)

    def describe(self) -> str:
        """Where the policy comes from, for a notebook's first line."""
        if self.source is not None:
            return f"{self.cfg.variant} policy from {self.source}"
        if self.meta.get("untrained"):
            return f"an UNTRAINED {self.cfg.variant} policy (no checkpoint found): no skill"
        return f"{self.cfg.variant} policy (in memory)"

    @property
    def cameras(self) -> tuple[str, ...]:
        """The cameras a query reads (``ModelConfig.views``, the head camera first)."""
        return self.cfg.views

    SAMPLER_FIELDS = InferenceConfig.sampler_fields()

    @property
    def inference(self) -> InferenceConfig:
        """The run-time settings this policy acts with (saved with its weights)."""
        return InferenceConfig(hold_start=self.hold_start, **asdict(self.sampler))

    def with_inference(self, inference: InferenceConfig) -> Policy:
        """This policy acting with ``inference`` (its start hold and sampler); changes it in
        place and returns it; a saved policy keeps the settings."""
        if not isinstance(inference, InferenceConfig):
            raise TypeError(f"inference must be an InferenceConfig, got {type(inference).__name__}")
        self.with_hold_start(inference.hold_start)
        return self.with_sampler(
            **{f: getattr(inference, f) for f in InferenceConfig.sampler_fields()}
        )

    def with_sampler(self, **fields) -> Policy:
        """This policy sampling its chunks otherwise (``SAMPLER_FIELDS``, those of its
        ``SamplerConfig``, e.g. ``action_noise_scale=0.0``); the weights are untouched. Changes
        it in place and returns it; a saved policy keeps the setting."""
        bad = sorted(set(fields) - set(self.SAMPLER_FIELDS))
        if bad:
            raise ValueError(f"{bad} are not sampler settings; those are {self.SAMPLER_FIELDS}")
        self.sampler = replace(self.sampler, **fields)  # validated by SamplerConfig
        return self

    def with_model(self, model: DynamicWAM, motion_cfg: MotionConfig | None = None) -> Policy:
        """A policy serving ``model`` with this one's VAE, statistics, normalisation, motion
        configuration (or ``motion_cfg``, e.g. for a model converted to another K), text
        encoder, camera and metadata (e.g. a grown estimator)."""
        return Policy(
            model,
            self.vae,
            descriptor_stats=self.descriptor_stats,
            state_norm=self.state_norm,
            action_norm=self.action_norm,
            motion_cfg=motion_cfg or self.motion_cfg,
            text_encoder=self.text,
            camera=self.camera,
            meta=dict(self.meta),
            sampler=self.sampler,
        )

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) the cameras render at for this policy (the simulator's default; every path
        resizes from there)."""
        return DEFAULT_IMAGE_SIZE

    def new_history(self) -> MotionHistory:
        keep = self.cfg.history_kind == "rgb" or self.cfg.estimator == "past"
        return MotionHistory(self.motion_cfg, keep_rgb=keep)

    def __call__(
        self,
        images: dict[str, np.ndarray],
        state: np.ndarray,
        history: MotionHistory,
        instruction: str,
        **kw,
    ) -> np.ndarray:
        """Actions (H, 8) in robot units for the current observation (see ``query``)."""
        t0 = time.perf_counter()
        obs = history.observation()
        return self.query(images, state, obs, instruction, _motion_start=t0, **kw)

    def _encode(self, images, state, motion: MotionObservation, instruction: str, t0: float):
        """The checked observation through the encoder: (WAMInputs, the part timestamps)."""
        if not isinstance(images, dict):
            raise TypeError(
                f"images must be a camera -> (H, W, 3) uint8 frame dict with {list(self.cameras)}, "
                f"got {type(images).__name__}"
            )
        self.encoder.check_cameras(images)
        for c in self.cameras:
            _check_observation(images[c], state, c, self.image_size)
        _check_motion(motion, self.motion_cfg)
        t1 = time.perf_counter()
        cond = self.encoder.query_condition(images, motion)
        t2 = time.perf_counter()
        x = self.encoder.query_inputs(cond, state, motion, instruction, images)
        return x, (t0, t1, t2, time.perf_counter())

    def _record_timing(self, t: tuple[float, ...]) -> None:
        t0, t1, t2, t3 = t
        t4 = time.perf_counter()
        self.timing = QueryTiming(
            1e3 * (t1 - t0), 1e3 * (t2 - t1), 1e3 * (t3 - t2), 1e3 * (t4 - t3), 1e3 * (t4 - t0)
        )

    @torch.no_grad()
    def query(
        self,
        images: dict[str, np.ndarray],
        state: np.ndarray,
        motion: MotionObservation,
        instruction: str,
        *,
        prefix: RTCPrefix | None = None,
        num_steps: int | None = None,
        cache: bool = True,
        generator: torch.Generator | None = None,
        _motion_start: float | None = None,
    ) -> np.ndarray:
        """Actions (H, 8) in robot units from an observation whose motion history is already
        computed (a real-time loop computes it while holding its history lock).

        With a ``prefix`` (``dwamlib.rtc.make_prefix``: the previous plan aligned with this
        chunk, its delay and weights) the chunk is sampled with real-time chunking, guided or
        hard-masked as the prefix says.
        """
        if prefix is not None and prefix.horizon != self.cfg.chunk:
            raise ValueError(
                f"the prefix spans {prefix.horizon} actions, the policy's chunk {self.cfg.chunk}: "
                "build it with RTCConfig(horizon=policy.cfg.chunk)"
            )
        t0 = time.perf_counter() if _motion_start is None else _motion_start
        x, t = self._encode(images, state, motion, instruction, t0)
        if prefix is None:
            a = predict(self.model, x, num_steps, cache, generator=generator, sampler=self.sampler)
        else:
            a = self._rtc_sample(x, prefix, num_steps, cache, generator)
        self._record_timing(t)
        return self.action_norm.denormalise(a[0].numpy())

    @torch.no_grad()
    def imagine(
        self,
        images: dict[str, np.ndarray],
        state: np.ndarray,
        motion: MotionObservation,
        instruction: str,
        *,
        num_steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> Imagined:
        """A chunk (without real-time chunking) and the future frames the video expert imagined
        while sampling it, decoded with the frozen VAE."""
        x, t = self._encode(images, state, motion, instruction, time.perf_counter())
        pred = sample(self.model, x, num_steps, generator=generator, sampler=self.sampler)
        self._record_timing(t)
        first = self.encoder.frame_latent(images)  # O_t alone (causal VAE)
        frames = self.vae.decode(torch.cat([first, pred.video], dim=2))[0, 1:].clamp(0, 1)
        return Imagined(
            self.action_norm.denormalise(pred.actions[0].numpy()),
            frames.permute(0, 2, 3, 1).numpy(),
        )

    def _rtc_sample(self, x, prefix: RTCPrefix, num_steps, cache, generator) -> torch.Tensor:
        cfg = self.cfg
        field = action_field(
            self.model, x, num_steps, cache, generator=generator, sampler=self.sampler
        )
        noise = draw_action_noise(cfg, 1, generator, self.sampler.action_noise_scale).to(
            field.dtype
        )
        y = np.zeros((cfg.chunk, cfg.action_size), dtype=np.float32)
        n = prefix.planned
        y[:n] = self.action_norm.normalise(prefix.actions[:n])
        y = torch.from_numpy(y)[None]
        if prefix.join == "hard":
            return hard_masked_denoise(
                field, noise, y, inference_delay=prefix.delay, sigmas=field.sigmas
            )
        return guided_denoise(
            field,
            noise,
            y,
            inference_delay=prefix.delay,
            prefix_end=prefix.end,
            schedule=prefix.schedule,
            max_guidance_weight=prefix.max_guidance_weight,
            sigmas=field.sigmas,
            guidance=prefix.guidance,
        )

    # ----------------------------------------------------------------------------------------
    def save(self, folder: str | os.PathLike, extra_meta: dict | None = None) -> Path:
        tensors = {f"model.{k}": v for k, v in self.model.state_dict().items()}
        tensors.update({f"vae.{k}": v for k, v in self.vae.state_dict().items()})
        meta = dict(
            kind="dwamlib-policy",
            model=self.cfg.to_dict(),
            descriptor_stats=self.descriptor_stats.to_dict(),
            state_norm=self.state_norm.to_dict(),
            action_norm=self.action_norm.to_dict(),
            motion=self.motion_cfg.to_dict(),
            camera=self.camera,
            sampler=asdict(self.sampler),
            **{**self.meta, **(extra_meta or {})},
        )
        return save_checkpoint(folder, tensors, meta)

    @classmethod
    def load(cls, folder: str | os.PathLike, text_encoder: TextEncoder | None = None) -> Policy:
        tensors, meta = load_checkpoint(folder)
        if meta.get("kind") != "dwamlib-policy":
            raise ValueError(
                f"{folder} is not a dwamlib policy checkpoint (kind {meta.get('kind')!r})"
            )
        cfg = ModelConfig.from_dict(meta["model"])
        # saved before the sampler had its own configuration: its settings in the model's
        old = {k: meta["model"][k] for k in MOVED_SAMPLER_FIELDS if k in meta["model"]}
        sampler = SamplerConfig(**meta.get("sampler", old))
        model, vae = DynamicWAM(cfg), CausalVideoVAE(cfg.vae)
        load_state_strict(model, tensors, "model.", str(folder))
        load_state_strict(vae, tensors, "vae.", str(folder))
        rest = {
            k: v
            for k, v in meta.items()
            if k
            not in (
                "kind",
                "model",
                "descriptor_stats",
                "state_norm",
                "action_norm",
                "motion",
                "camera",
                "sampler",
                "weights_sha256",
            )
        }
        if "aux_norm" in rest:  # saved before the estimator's one name (docs/levers.md)
            rest["target_norm"] = rest.pop("aux_norm")
        return cls(
            model,
            vae,
            descriptor_stats=DescriptorStats.from_dict(meta["descriptor_stats"]),
            state_norm=Normalizer.from_dict(meta["state_norm"]),
            action_norm=Normalizer.from_dict(meta["action_norm"]),
            motion_cfg=MotionConfig.from_dict(meta["motion"]),
            text_encoder=text_encoder,
            camera=meta["camera"],
            meta=rest,
            sampler=sampler,
        )

    # Hub-style folders ----------------------------------------------------------------------
    def save_pretrained(
        self,
        folder: str | os.PathLike,
        *,
        recipe: dict | None = None,
        results: dict | None = None,
    ) -> Path:
        """This policy as a folder a Hub user recognises: the hashed checkpoint
        (``weights.safetensors``, ``meta.json``), ``config.json`` and a model card
        (``README.md``) with the Hub's YAML metadata, ``recipe`` (``Recipe.to_dict``) and the
        measured ``results`` ({"protocol": str, "summary": a ``rollout.summarise`` block})
        (``dwamlib.model.card``)."""

        folder = self.save(folder)
        write_hub_files(folder, self, recipe, results)
        return folder

    @classmethod
    def from_pretrained(
        cls, name_or_folder: str | os.PathLike, *, revision: str | None = None
    ) -> Policy:
        """A policy from a ``save_pretrained`` folder (or any checkpoint folder), its hashes
        verified; a ``config.json`` that describes another checkpoint is refused. A name
        ``owner/repo`` that is no folder here is downloaded from the Hugging Face Hub (online
        only, with ``huggingface_hub``)."""

        folder = Path(name_or_folder)
        if not folder.exists():
            folder = _hub_snapshot(str(name_or_folder), revision)
        check_hub_config(folder)
        policy = cls.load(folder)
        policy.source = str(folder)
        return policy

    def push_to_hub(self, repo_id: str, *, private: bool = True, **save_kwargs) -> str:
        """Upload ``save_pretrained``'s folder to the Hub as ``repo_id`` (the user's choice;
        needs a network and a token, ``huggingface-cli login``). Returns the commit URL."""

        from huggingface_hub import HfApi

        api = HfApi()
        api.create_repo(repo_id, private=private, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:
            self.save_pretrained(tmp, **save_kwargs)
            info = api.upload_folder(repo_id=repo_id, folder_path=tmp)
        return str(info)


def _hub_snapshot(name: str, revision: str | None) -> Path:
    """The local copy of Hub repository ``name`` (``owner/repo``)."""

    if not re.fullmatch(r"[\w.-]+/[\w.-]+", name):
        raise FileNotFoundError(
            f"{name!r} is neither a folder here nor a Hub repository id (owner/repo)"
        )
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(name, revision=revision))
    except Exception as e:  # offline, unknown repository, no access
        raise FileNotFoundError(
            f"{name!r} is not a folder here and could not be fetched from the Hub: {e}"
        ) from None


def pretrained_candidates(variant: str = "full") -> list[Path]:
    """The folders ``Policy.load_pretrained`` looks at, in order."""
    repo = Path(__file__).resolve().parents[1]
    roots = list(dict.fromkeys([Path.cwd(), Path.cwd().parent, repo]))
    rel = [
        Path("data") / "policies" / variant,
        Path("runs") / "competent" / variant / "policy",  # train --recipe competent
        Path("runs") / "reproduce" / "runs" / variant / "policy",  # reproduce
    ]
    env = os.environ.get("DWAM_POLICY")
    out = [Path(env)] if env else []
    return out + [root / r for r in rel for root in roots]
