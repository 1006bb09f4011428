"""The frozen video VAE: a small causal VAE with Wan2.2's structure, and an adapter for
diffusers' ``AutoencoderKLWan`` (dwamlib's stand-in for the paper's frozen Wan2.2 VAE).

Structure (as Wan2.2's VAE, at a tiny size): a 2x2 patchify of the frames, causal 3D convolutions
(time is padded on the past side only, so latent frame j never sees frames after its own), spatial
downsampling by 2 per level and causal temporal downsampling so that 1 + 4k frames become 1 + k
latent frames (the first frame is encoded on its own), channel RMS norms (no statistics over time,
which would break causality), and per-channel latent normalisation statistics. Frames are
(B, T, 3, H, W) in [0, 1]; latents (B, C, T', h, w), normalised.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dwamlib.model.config import VAEConfig


class CausalConv3d(nn.Conv3d):
    """3D convolution padded causally in time (past only) and symmetrically in space."""

    def __init__(self, cin, cout, kernel=3, stride=(1, 1, 1)):
        super().__init__(cin, cout, kernel, stride=stride, padding=0)
        k = self.kernel_size
        self._pad = (k[2] // 2, k[2] // 2, k[1] // 2, k[1] // 2, k[0] - 1, 0)

    def forward(self, x):
        x = F.pad(x, self._pad[:4])
        x = F.pad(x, (0, 0, 0, 0, self._pad[4], 0), mode="replicate")
        return super().forward(x)


class ChannelRMSNorm(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels, 1, 1, 1))

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(1, keepdim=True) + 1e-6) * self.weight


class ResBlock(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.body = nn.Sequential(
            ChannelRMSNorm(cin),
            nn.SiLU(),
            CausalConv3d(cin, cout),
            ChannelRMSNorm(cout),
            nn.SiLU(),
            CausalConv3d(cout, cout),
        )
        self.skip = nn.Conv3d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x):
        return self.skip(x) + self.body(x)


def patchify(x: torch.Tensor, p: int = 2) -> torch.Tensor:
    """(B, C, T, H, W) -> (B, C p^2, T, H / p, W / p)."""
    b, c, t, h, w = x.shape
    x = x.view(b, c, t, h // p, p, w // p, p).permute(0, 1, 4, 6, 2, 3, 5)
    return x.reshape(b, c * p * p, t, h // p, w // p)


def unpatchify(x: torch.Tensor, p: int = 2) -> torch.Tensor:
    b, cp, t, h, w = x.shape
    c = cp // (p * p)
    x = x.view(b, c, p, p, t, h, w).permute(0, 1, 4, 5, 2, 6, 3)
    return x.reshape(b, c, t, h * p, w * p)


class CausalVideoVAE(nn.Module):
    def __init__(self, cfg: VAEConfig = VAEConfig()):
        super().__init__()
        self.cfg = cfg
        c = cfg.base_channels
        levels = cfg.spatial_downsamples
        enc = [CausalConv3d(12, c)]
        ch = c
        for i in range(levels):
            t_down = 2 if i < cfg.temporal_downsamples else 1
            nxt = c * 2 ** min(i + 1, 2)
            enc += [ResBlock(ch, nxt), CausalConv3d(nxt, nxt, 3, stride=(t_down, 2, 2))]
            ch = nxt
        for _ in range(levels, cfg.temporal_downsamples):  # extra temporal-only levels
            enc += [ResBlock(ch, ch), CausalConv3d(ch, ch, 3, stride=(2, 1, 1))]
        enc += [
            ResBlock(ch, ch),
            ChannelRMSNorm(ch),
            nn.SiLU(),
            CausalConv3d(ch, 2 * cfg.latent_channels),
        ]
        self.encoder = nn.Sequential(*enc)
        self.dec_in = CausalConv3d(cfg.latent_channels, ch)
        self.dec_blocks = nn.ModuleList()
        self._t_up = []
        for i in reversed(range(max(levels, cfg.temporal_downsamples))):
            nxt = c * 2 ** min(i, 2) if i < levels else ch
            self.dec_blocks.append(nn.ModuleList([ResBlock(ch, nxt), CausalConv3d(nxt, nxt)]))
            self._t_up.append((i < cfg.temporal_downsamples, i < levels))
            ch = nxt
        self.dec_out = nn.Sequential(
            ResBlock(ch, c), ChannelRMSNorm(c), nn.SiLU(), CausalConv3d(c, 12)
        )
        self.register_buffer("latent_mean", torch.zeros(cfg.latent_channels))
        self.register_buffer("latent_std", torch.ones(cfg.latent_channels))

    # ----------------------------------------------------------------------------------------
    def _check(self, video: torch.Tensor) -> None:
        if video.dim() != 5 or video.shape[2] != 3:
            raise ValueError(f"video must be (B, T, 3, H, W), got {tuple(video.shape)}")
        self.cfg.latent_frames(video.shape[1])
        h, w = video.shape[-2:]
        f = self.cfg.spatial_factor
        if h % f or w % f:
            raise ValueError(f"frame size {h}x{w} is not divisible by {f}")

    def encode_distribution(self, video: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Un-normalised posterior mean and log-variance: (B, C, T', h, w) each."""
        self._check(video)
        x = video.permute(0, 2, 1, 3, 4) * 2 - 1  # (B, 3, T, H, W) in [-1, 1]
        mu, logvar = self.encoder(patchify(x)).chunk(2, dim=1)
        return mu, logvar.clamp(-20, 10)

    def normalise(self, z: torch.Tensor) -> torch.Tensor:
        return (z - self.latent_mean[:, None, None, None]) / self.latent_std[:, None, None, None]

    def denormalise(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.latent_std[:, None, None, None] + self.latent_mean[:, None, None, None]

    def encode(self, video: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, H, W) in [0, 1], T = 1 + 4k -> normalised latents (B, C, 1 + k, h, w)."""
        mu, _ = self.encode_distribution(video)
        return self.normalise(mu)

    def decode_raw(self, z: torch.Tensor) -> torch.Tensor:
        x = self.dec_in(z)
        for (res, conv), (t_up, s_up) in zip(self.dec_blocks, self._t_up, strict=True):
            x = res(x)
            if t_up:  # causal temporal upsampling: the first frame stays single
                x = torch.cat([x[:, :, :1], x[:, :, 1:].repeat_interleave(2, dim=2)], dim=2)
            if s_up:
                x = F.interpolate(x, scale_factor=(1, 2, 2), mode="nearest")
            x = conv(x)
        x = unpatchify(self.dec_out(x))
        return ((x + 1) / 2).permute(0, 2, 1, 3, 4)  # (B, T, 3, H, W)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Normalised latents (B, C, 1 + k, h, w) -> frames (B, 1 + 4k, 3, H, W) (not clipped)."""
        return self.decode_raw(self.denormalise(z))

    @torch.no_grad()
    def fit_latent_statistics(self, videos: torch.Tensor) -> None:
        """Set the per-channel latent mean and std from a batch of videos."""
        mu, _ = self.encode_distribution(videos)
        self.latent_mean.copy_(mu.mean(dim=(0, 2, 3, 4)))
        self.latent_std.copy_(mu.std(dim=(0, 2, 3, 4)).clamp_min(1e-4))

    def freeze(self) -> CausalVideoVAE:
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)
        return self


class WanVAEAdapter(nn.Module):
    """The same interface over diffusers' ``AutoencoderKLWan`` (for the real Wan2.2 VAE).

    ``WanVAEAdapter.from_pretrained(path)`` loads weights from disk (``pip install dwamlib[wan]``);
    ``WanVAEAdapter(AutoencoderKLWan(...))`` wraps any configuration.
    """

    def __init__(self, vae):
        super().__init__()
        self.vae = vae
        cfg = vae.config
        self.register_buffer("latent_mean", torch.tensor(cfg.latents_mean, dtype=torch.float32))
        self.register_buffer("latent_std", torch.tensor(cfg.latents_std, dtype=torch.float32))
        self.temporal_factor = 2 ** sum(bool(t) for t in cfg.temperal_downsample)

    @classmethod
    def from_pretrained(cls, path: str, **kwargs) -> WanVAEAdapter:
        try:
            from diffusers import AutoencoderKLWan
        except ImportError as e:
            raise ImportError(
                "the Wan2.2 VAE adapter needs diffusers: pip install 'dwamlib[wan]'"
            ) from e
        return cls(AutoencoderKLWan.from_pretrained(path, **kwargs))

    def encode(self, video: torch.Tensor) -> torch.Tensor:
        if video.dim() != 5 or video.shape[2] != 3:
            raise ValueError(f"video must be (B, T, 3, H, W), got {tuple(video.shape)}")
        x = video.permute(0, 2, 1, 3, 4) * 2 - 1
        z = self.vae.encode(x).latent_dist.mode()
        return (z - self.latent_mean.view(1, -1, 1, 1, 1)) / self.latent_std.view(1, -1, 1, 1, 1)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        z = z * self.latent_std.view(1, -1, 1, 1, 1) + self.latent_mean.view(1, -1, 1, 1, 1)
        x = self.vae.decode(z).sample
        return ((x + 1) / 2).permute(0, 2, 1, 3, 4)


def vae_loss(
    vae: CausalVideoVAE,
    video: torch.Tensor,
    kl_weight: float = 1e-4,
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """Reconstruction (L1 + L2 on [0, 1] frames) plus a small KL term, for Stage 0a."""
    mu, logvar = vae.encode_distribution(video)
    eps = torch.randn(mu.shape, generator=generator).to(mu)
    z = mu + torch.exp(0.5 * logvar) * eps
    recon = vae.decode_raw(z)
    rec = (recon - video).abs().mean() + (recon - video).pow(2).mean()
    kl = 0.5 * (mu.pow(2) + logvar.exp() - 1 - logvar).mean()
    return {"loss": rec + kl_weight * kl, "reconstruction": rec, "kl": kl}
