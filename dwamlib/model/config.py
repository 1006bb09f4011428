"""Model configuration with the paper's values and named presets (the paper's Section 3.1 and
appendix "DynamicWAM Model Configuration").

``ModelConfig.paper()`` is the paper's configuration (appendix "Model Configuration"): a 12-layer
Wan2.2-style video expert (d 2048, FFN 8192, 16 heads of 128) and a 12-layer action expert
(d 768, FFN 3072) that shares the attention space of the video expert in every layer (joint
world-action attention), 16-step action chunks, K = 4 kinematic tokens and 4 registers.
``tiny()`` keeps that structure at a size that trains on a 2-core CPU; ``teacher_tiny()`` is the
larger video model that the tiny video expert is distilled from.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

# what the target estimator estimates (from the recorded privileged state): the target relative
# to the grip point (m) and the target's velocity (m/s)
ESTIMATE_FIELDS = ("dx", "dy", "dz", "vx", "vy", "vz")
ESTIMATOR_INPUTS = ("motion", "past")
# the levers of the competent-policy study that the recipe does not keep (docs/levers.md): a
# checkpoint that used one loads only at the commit the lever log names
RETIRED_FIELDS = {
    "action_samples": 1,
    "estimate_shifts": 0,
    "aux_target_frame": False,
    "aux_target_image_size": None,
    "aux_target_wrist": False,
    "action_direct": 0,
}
LEVER_COMMIT = "1e3e048"
# the sampler's settings, saved in model configurations before they became ``SamplerConfig``
MOVED_SAMPLER_FIELDS = ("sampling_steps", "cached_video_steps", "action_noise_scale")

# views tiled below the head view, side by side at half its size (the release: two wrists)
MAX_TILES = 2

VARIANTS = ("static", "flow_only", "kinematic_only", "full")
# a control the paper does not run: the past RGB frames at the history endpoints in place of the
# flow renderings, same geometry, no kinematic tokens (compare with flow_only)
CONTROL_VARIANTS = ("rgb_history",)


@dataclass(frozen=True)
class VAEConfig:
    """A causal video VAE with Wan2.2's structure: 2x2 patchify, causal 3D convolutions, 1+4k."""

    latent_channels: int = 16  # Wan2.2: 48
    base_channels: int = 16
    spatial_downsamples: int = 2  # after the 2x2 patchify: total spatial factor 2 * 2^n
    temporal_downsamples: int = 2  # 1 + 4k frames -> 1 + k latents
    image_size: tuple[int, int] = (64, 64)

    @property
    def spatial_factor(self) -> int:
        return 2 * 2**self.spatial_downsamples

    @property
    def temporal_factor(self) -> int:
        return 2**self.temporal_downsamples

    def latent_frames(self, frames: int) -> int:
        f = self.temporal_factor
        if frames < 1 or (frames - 1) % f:
            raise ValueError(f"the VAE encodes 1 + {f}k frames, got {frames}")
        return 1 + (frames - 1) // f


@dataclass(frozen=True)
class ModelConfig:
    # video expert (Wan2.2 block)
    video_layers: int = 12
    video_dim: int = 2048
    video_ffn: int = 8192
    heads: int = 16  # attention heads, shared by both experts (joint attention)
    head_dim: int = 128
    patch: tuple[int, int, int] = (1, 2, 2)  # (t, h, w) patch of the latent grid
    latent_channels: int = 48
    latent_grid: tuple[int, int] = (12, 10)  # (h, w) of one latent frame
    condition_latent_frames: int = 2  # VAE([R_1..R_K, O_t]): 5 frames -> 2 latents
    future_latent_frames: int = 2  # paper: 8 future frames -> 2 latents
    text_dim: int = 4096  # UMT5-XXL; 384 for the sentence encoder used here
    text_tokens: int = 32  # maximum text tokens kept
    # action expert
    action_layers: int = 12
    action_dim: int = 768
    action_ffn: int = 3072
    chunk: int = 16  # H
    state_size: int = 8  # 8 for the FR3 (7 joints + gripper), 14 for DOMINO's dual arm
    action_size: int = 8
    history_count: int = 4  # K kinematic tokens
    registers: int = 4
    descriptor_size: int = 12
    # flow matching
    train_timesteps: int = 1000
    shift: float = 5.0  # the sigma schedule's, training and sampling alike (the paper's 5)
    # (the sampler's settings, steps and noise scale, are ``model.sampling.SamplerConfig``)
    variant: str = "full"
    # the camera layout of the observation (the release's multi-view composite): the first view is
    # the head camera, whose frames also feed the
    # history flow; the others are tiled below it at half its size; ("head",): one view
    views: tuple[str, ...] = ("head",)
    # the target estimator (a deviation from the paper; docs/levers.md): a small CoordConv net
    # estimates where the target is relative to the grip point and how it moves
    # (ESTIMATE_FIELDS) from the current head frame and what the input names, and the state
    # token reads the estimate (``TargetEstimator``). "motion": the variant's own motion
    # channels and nothing else (paper "History-Flow Conditioning"): the K history-flow
    # renderings stacked with the frame where the variant has flow (the rgb_history control's
    # past frames where that is its history), the K standardised kinematic descriptors with
    # their validity flags where it has kinematic tokens; static reads the frame alone.
    # "past": the raw past head frames at the K intervals' start points instead (the
    # extension row: motion from outside the paper's channels). None: no estimator.
    estimator: str | None = None
    vae: VAEConfig = VAEConfig(
        latent_channels=48, image_size=(192, 160), spatial_downsamples=3, base_channels=96
    )

    def __post_init__(self) -> None:
        def need(cond, field, why):
            if not cond:
                raise ValueError(f"ModelConfig.{field}={getattr(self, field)!r} is invalid: {why}")

        for f in (
            "video_layers",
            "video_dim",
            "video_ffn",
            "heads",
            "head_dim",
            "action_layers",
            "action_dim",
            "action_ffn",
            "chunk",
            "state_size",
            "action_size",
            "text_dim",
            "text_tokens",
            "train_timesteps",
        ):
            need(
                isinstance(getattr(self, f), int) and getattr(self, f) >= 1,
                f,
                "must be an integer >= 1",
            )
        need(
            self.action_layers == self.video_layers,
            "action_layers",
            f"joint attention pairs every layer: must equal video_layers={self.video_layers}",
        )
        need(
            self.head_dim % 2 == 0 and self.head_dim >= 8,
            "head_dim",
            "must be even and >= 8 for 3D RoPE",
        )
        need(
            self.video_dim == self.heads * self.head_dim,
            "video_dim",
            f"Wan's attention works in the model width: must equal heads x head_dim = "
            f"{self.heads * self.head_dim}",
        )
        need(self.history_count >= 1, "history_count", "must be >= 1")
        need(
            self.estimator is None or self.estimator in ESTIMATOR_INPUTS,
            "estimator",
            f"must be None (no target estimator) or what it reads, one of {ESTIMATOR_INPUTS}",
        )
        need(self.registers >= 0, "registers", "must be >= 0")
        need(
            self.variant in VARIANTS + CONTROL_VARIANTS,
            "variant",
            f"must be one of {VARIANTS + CONTROL_VARIANTS}",
        )
        need(self.shift > 0, "shift", "must be > 0")
        need(
            self.condition_latent_frames >= 1 and self.future_latent_frames >= 1,
            "future_latent_frames",
            "condition and future latent frames must be >= 1",
        )
        need(
            isinstance(self.views, tuple)
            and 1 <= len(self.views) <= 1 + MAX_TILES
            and len(set(self.views)) == len(self.views)
            and all(isinstance(v, str) and v for v in self.views),
            "views",
            f"must be 1 to {1 + MAX_TILES} distinct camera names, the head camera first",
        )
        if len(self.views) > 1:
            hh, hw = self.vae.image_size
            need(
                hh % 2 == 0 and hw % 2 == 0,
                "views",
                f"the other views are tiled at half the head's {hh}x{hw}: it must be even",
            )
        pt, ph, pw = self.patch
        h, w = self.latent_grid
        need(h % ph == 0 and w % pw == 0, "latent_grid", f"must be divisible by patch {self.patch}")
        fh, fw = self.frame_size
        f = self.vae.spatial_factor
        need(
            fh % f == 0 and fw % f == 0 and (h, w) == (fh // f, fw // f),
            "latent_grid",
            f"the {fh}x{fw} frame of views {self.views} encodes to a "
            f"{fh // f}x{fw // f} latent grid (VAE factor {f})",
        )
        need(pt == 1, "patch", "the temporal patch must be 1")
        if self.uses_flow:
            want = self.vae.latent_frames(self.condition_frames)
            need(
                self.condition_latent_frames == want,
                "condition_latent_frames",
                f"K = {self.history_count} history frames + the current image "
                f"(+ {self.condition_pad} black padding frames) encode to {want} latent frames",
            )

    # ----------------------------------------------------------------------------------------
    @property
    def attn_dim(self) -> int:
        return self.heads * self.head_dim

    @property
    def uses_flow(self) -> bool:
        """History frames in the condition: flow renderings, black frames for kinematic_only,
        past RGB frames for the rgb_history control."""
        return self.variant != "static"

    @property
    def history_kind(self) -> str:
        """What fills the K history slots of the condition: none, flow, black or rgb."""
        return {"static": "none", "kinematic_only": "black", "rgb_history": "rgb"}.get(
            self.variant, "flow"
        )

    @property
    def uses_kinematic_tokens(self) -> bool:
        return self.variant in ("kinematic_only", "full")

    @property
    def estimator_history(self) -> str:
        """Which history frames the estimator stacks with the current frame: "rgb" (the raw
        past head frames: ``estimator="past"``, or the rgb_history control's own channel),
        "flow" (the history-flow renderings of a flow variant) or "none"."""
        if self.estimator is None:
            return "none"
        if self.estimator == "past":
            return "rgb"
        return self.history_kind if self.history_kind in ("flow", "rgb") else "none"

    @property
    def estimator_history_frames(self) -> int:
        """How many history frames the estimator reads beside the current frame (K or 0)."""
        return 0 if self.estimator_history == "none" else self.history_count

    @property
    def estimator_kinematics(self) -> int:
        """The width of the estimator's kinematic input: K x (12 + 2) (the standardised
        descriptors, zeroed where invalid, and the two validity flags per interval) where it
        reads the motion channels of a variant with kinematic tokens, else 0."""
        if self.estimator == "motion" and self.uses_kinematic_tokens:
            return self.history_count * (self.descriptor_size + 2)
        return 0

    @property
    def frame_size(self) -> tuple[int, int]:
        """(H, W) of the frames the VAE encodes: the head view at ``vae.image_size`` alone, or
        with the other views in a row of half-size tiles below it (``compose_views``)."""
        return _frame_size(self.vae, self.views)

    def with_views(self, views: tuple[str, ...]) -> ModelConfig:
        """The same model on another camera layout (its latent grid follows the frame size)."""
        return replace(self, **_fit_views(self.vae, tuple(views)))

    def with_history(self, history_count: int) -> ModelConfig:
        """The same model on K = ``history_count`` history intervals (the motion sweep's K2 /
        K8, the paper's "Additional Ablation Studies"): its condition latent frame count follows K
        (K 8 -> 3)."""
        return replace(self, **_fit_condition({"vae": self.vae}, {"history_count": history_count}))

    @property
    def tokens_per_latent_frame(self) -> int:
        return (self.latent_grid[0] // self.patch[1]) * (self.latent_grid[1] // self.patch[2])

    @property
    def condition_pad(self) -> int:
        """Black frames put before R_1 so that the VAE sees 1 + 4k frames (K = 2 -> 2; 0 for the
        paper's K = 4). Black is what an invalid interval renders to: no frame is invented."""
        return self.condition_frames - self.history_count - 1 if self.uses_flow else 0

    @property
    def condition_frames(self) -> int:
        """Frames given to the VAE for the condition: [pad, R_1..R_K, O_t], or [O_t] for static."""
        return _condition_frames(self.history_count, self.vae) if self.uses_flow else 1

    @property
    def condition_tokens(self) -> int:
        lf = self.condition_latent_frames if self.uses_flow else 1
        return lf * self.tokens_per_latent_frame

    @property
    def future_tokens(self) -> int:
        return self.future_latent_frames * self.tokens_per_latent_frame

    @property
    def action_tokens(self) -> int:
        """1 state + H actions + K kinematic (if used) + registers."""
        k = self.history_count if self.uses_kinematic_tokens else 0
        return 1 + self.chunk + k + self.registers

    def with_variant(self, variant: str) -> ModelConfig:
        return replace(self, variant=variant)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        d = _migrate(dict(d))
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"ModelConfig got unknown fields: {sorted(unknown)}")
        if "vae" in d and isinstance(d["vae"], dict):
            v = dict(d["vae"])
            v["image_size"] = tuple(v["image_size"])
            d["vae"] = VAEConfig(**v)
        for k in ("patch", "latent_grid", "views"):
            if d.get(k) is not None:
                d[k] = tuple(d[k])
        return cls(**d)

    # ----------------------------------------------------------------------------------------
    # presets
    @classmethod
    def paper(cls, **overrides) -> ModelConfig:
        """The paper's configuration (849.2M video + 139.6M action parameters)."""
        return cls(**_fit_condition({}, overrides))

    @classmethod
    def tiny(cls, **overrides) -> ModelConfig:
        """Trains on a 2-core CPU: 64x64 images -> 8x8x16 latents; video wider than action."""
        # 6 heads of 32: the video stream dominates the compute, as in the paper
        base = dict(
            _TINY_COMMON, video_layers=4, video_dim=192, video_ffn=576, heads=6, action_layers=4
        )
        return cls(**_fit_condition(base, overrides))

    @classmethod
    def teacher_tiny(cls, **overrides) -> ModelConfig:
        """The larger video model of the tiny preset (distillation teacher): 8 layers, d 256."""
        base = dict(
            _TINY_COMMON, video_layers=8, video_dim=256, video_ffn=768, heads=8, action_layers=8
        )
        return cls(**_fit_condition(base, overrides))


def _fit_condition(base: dict, overrides: dict) -> dict:
    """The preset with ``overrides``; a changed ``history_count`` brings its condition latent
    frame count along unless that is given too."""
    out = dict(base, **overrides)
    if "history_count" in overrides and "condition_latent_frames" not in overrides:
        vae = out.get("vae", ModelConfig.__dataclass_fields__["vae"].default)
        out["condition_latent_frames"] = vae.latent_frames(
            _condition_frames(out["history_count"], vae)
        )
    if "views" in overrides and "latent_grid" not in overrides:
        vae = out.get("vae", ModelConfig.__dataclass_fields__["vae"].default)
        out.update(_fit_views(vae, tuple(overrides["views"])))
    return out


def drop_retired(d: dict, what: str = "this checkpoint", retired: dict | None = None) -> dict:
    """``d`` without the retired levers (``retired``, by default the model's
    ``RETIRED_FIELDS``), in place: one at its neutral value is dropped, one in use is refused,
    naming ``what`` holds it and the commit that still runs it (docs/levers.md)."""
    for field, neutral in (RETIRED_FIELDS if retired is None else retired).items():
        value = d.pop(field, neutral)
        if value != neutral:
            _refuse(field, value, what)
    return d


def _refuse(field: str, value, what: str = "this checkpoint"):
    raise ValueError(
        f"{what}: the retired lever {field}={value!r} is in use (docs/levers.md); load it at "
        f"commit {LEVER_COMMIT}"
    )


def _migrate(d: dict) -> dict:
    """A configuration saved before the lever study's retirement, in today's fields: the
    estimator's ``aux_target_*`` switches become ``estimator``; the retired levers go
    (``drop_retired``); the sampler's settings go (``MOVED_SAMPLER_FIELDS``: a saved policy's
    are read by ``Policy.load``)."""
    drop_retired(d)
    for field in MOVED_SAMPLER_FIELDS:  # the policy's ``sampler`` now (``Policy.load`` reads them)
        d.pop(field, None)
    old = [k for k in d if k.startswith("aux_target_")]
    if not old:
        return d
    o = {k: d.pop(k) for k in old}
    if not o.get("aux_target_size"):
        d["estimator"] = None
        return d
    # (the value the recipe keeps, the old default)
    kept = {
        "aux_target_mode": ("token", "head"),
        "aux_target_pixels": (True, False),
        "aux_target_latents": (False, True),
        "aux_target_state": (False, True),
    }
    for field, (value, default) in kept.items():
        if o.get(field, default) != value:
            _refuse(field, o.get(field, default))
    if o.get("aux_target_past"):
        d["estimator"] = "past"
    elif o.get("aux_target_motion"):
        d["estimator"] = "motion"
    else:
        _refuse("aux_target_motion", o.get("aux_target_motion", False))
    return d


def pixel_fold(size: tuple[int, int]) -> int:
    """The side r of the r x r cells of pixels the estimator folds along channels before its
    convolutions (``nn.PixelUnshuffle``): 1 below 128 px (a 64 px frame, a 96 x 64 composite),
    2 from 128 px, 4 from 256 px, so the convolutions see the grid of a 64 px frame. A folded
    frame's sides must divide by r."""
    r = 1
    while max(size) >= 128 * r:
        r *= 2
    return r


def _fit_views(vae: VAEConfig, views: tuple[str, ...]) -> dict:
    """``views`` and the latent grid of their composite frame."""
    fh, fw = _frame_size(vae, views)
    return dict(views=views, latent_grid=(fh // vae.spatial_factor, fw // vae.spatial_factor))


def _frame_size(vae: VAEConfig, views: tuple[str, ...]) -> tuple[int, int]:
    """(H, W) of the composite of ``views``: the head at ``vae.image_size``, the others in a row
    of half-size tiles below it (``dwamlib.model.inputs.compose_views``)."""
    h, w = vae.image_size
    return (h + h // 2, w) if len(views) > 1 else (h, w)


def _condition_frames(history_count: int, vae: VAEConfig) -> int:
    """K history frames + the current image, padded up to the VAE's 1 + 4k frames."""
    return history_count + 1 + (-history_count) % vae.temporal_factor


# what the tiny student and its teacher share: the latent space, the text, the action expert
_TINY_COMMON = dict(
    head_dim=32,
    latent_channels=16,
    latent_grid=(8, 8),
    condition_latent_frames=2,
    future_latent_frames=1,
    text_dim=384,
    text_tokens=16,
    action_dim=64,
    action_ffn=192,
    vae=VAEConfig(),
)


@dataclass(frozen=True)
class Preset:
    """A model size: the policy's configuration and, where it can be trained here, the video
    model it distils from (Stage 0b / 1). ``train --preset NAME`` and ``PipelineConfig.preset``
    read it through ``get_preset``."""

    name: str
    model: Callable[..., ModelConfig]
    teacher: Callable[..., ModelConfig] | None = None
    about: str = ""

    def config(self, **overrides) -> ModelConfig:
        return self.model(**overrides)

    def teacher_config(self, **overrides) -> ModelConfig:
        if self.teacher is None:
            raise ValueError(f"the {self.name!r} preset has no teacher to train here: {self.about}")
        return self.teacher(**overrides)

    @property
    def trainable(self) -> bool:
        return self.teacher is not None


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            "tiny",
            ModelConfig.tiny,
            ModelConfig.teacher_tiny,
            "trains on a 2-core CPU: 64x64 images, a 4-layer d-192 video expert distilled from "
            "an 8-layer d-256 teacher, a 4-layer d-64 action expert",
        ),
        Preset(
            "paper",
            ModelConfig.paper,
            None,
            "the paper's configuration, for shapes, parameter counts and latency; its VAE is "
            "Wan2.2's and its teacher Wan2.2 5B, neither of which is available here",
        ),
    )
}
DEFAULT_PRESET = "tiny"


def get_preset(name: str = DEFAULT_PRESET) -> Preset:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; presets: {list(PRESETS)}")
    return PRESETS[name]


def trainable_presets() -> list[str]:
    return [n for n, p in PRESETS.items() if p.trainable]
