"""Pictures of the model: the token layout of both streams and parameter tables."""

from __future__ import annotations

import matplotlib.pyplot as plt
from matplotlib.patches import Rectangle

from dwamlib.model.config import ModelConfig

COLOURS = {
    "condition": "#4c78a8",
    "future": "#9ecae9",
    "state": "#f58518",
    "action": "#ffbf79",
    "kinematic": "#54a24b",
    "register": "#b5b5b5",
}


def token_layout(cfg: ModelConfig) -> dict[str, list[tuple[str, int]]]:
    """The two token streams in order, as (kind, count) runs."""
    video = [("condition", cfg.condition_tokens), ("future", cfg.future_tokens)]
    action = [("state", 1), ("action", cfg.chunk)]
    if cfg.uses_kinematic_tokens:
        action.append(("kinematic", cfg.history_count))
    if cfg.registers:
        action.append(("register", cfg.registers))
    return {"video": video, "action": action}


def plot_token_layout(cfg: ModelConfig, title: str | None = None):
    """Both streams as rows of coloured cells; joint attention spans all of them."""
    layout = token_layout(cfg)
    total = max(sum(n for _, n in runs) for runs in layout.values())
    fig, ax = plt.subplots(figsize=(12, 2.6))
    for row, (stream, runs) in enumerate(layout.items()):
        x = 0
        y = 1 - row
        for j, (kind, n) in enumerate(runs):
            for i in range(n):
                ax.add_patch(Rectangle((x + i, y), 0.92, 0.8, color=COLOURS[kind]))
            # short runs alternate their labels between two heights so they do not overlap
            ax.text(
                x + n / 2,
                y + 0.85 + 0.3 * (j % 2),
                f"{kind} x{n}",
                ha="center",
                va="bottom",
                fontsize=8,
            )
            x += n
        ax.text(-1, y + 0.4, f"{stream} stream\n({x} tokens)", ha="right", va="center", fontsize=9)
    ax.set_xlim(-12, total + 1)
    ax.set_ylim(-0.3, 2.5)
    ax.axis("off")
    ax.set_title(
        title
        or f"token layout ({cfg.variant}); every layer attends jointly over all "
        f"{sum(n for r in layout.values() for _, n in r)} tokens",
        fontsize=10,
    )
    return fig
