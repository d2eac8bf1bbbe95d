"""The success curve of one run as a PNG (matplotlib, Agg: no display, no global pyplot
state): success from rho_0 at each evaluation with its 95% Wilson band, the greedy
policy's success (and, with ``RunConfig.eval_memory``, the greedy policy's with a memory of
the moves tried) beside it, and the deployable checkpoint marked."""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np

Point = tuple[int, float]  # (env steps, value)


def _xy(points: Sequence[Point]) -> tuple[np.ndarray, np.ndarray]:
    pts = sorted(points)
    return np.array([p[0] for p in pts], dtype=float), np.array([p[1] for p in pts], dtype=float)


def env_steps_formatter():
    """Tick labels for an env-step axis: 500, 1k, 2.5k, 30k (shared with the sweep figure)."""
    from matplotlib.ticker import FuncFormatter

    return FuncFormatter(lambda v, _: f"{v / 1000:g}k" if abs(v) >= 1000 else f"{v:g}")


def success_curve_png(title: str, sampled: Sequence[Point], low: Sequence[Point] = (), high: Sequence[Point] = (),
                      greedy: Sequence[Point] = (), deployable_step: int | None = None, episodes: int | None = None,
                      dpi: int = 110, memory: Sequence[Point] = ()) -> bytes:
    """The figure's PNG bytes. ``sampled``, ``low``, ``high``, ``greedy`` and ``memory``
    (greedy with a memory of the moves tried) are (env steps, value) points; the band
    is drawn where both bounds are known."""
    if not sampled:
        raise ValueError("success_curve_png needs at least one evaluation, got none")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.0))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    x, y = _xy(sampled)
    label = "sampled" + (f" ({episodes} episodes an evaluation)" if episodes else "")
    ax.plot(x, y, marker="o", markersize=4, linewidth=1.8, color="tab:blue", label=label, zorder=3, clip_on=False)
    bounds_low, bounds_high = dict(low), dict(high)
    steps = [s for s in x if s in bounds_low and s in bounds_high]
    if steps:
        ax.fill_between(steps, [bounds_low[s] for s in steps], [bounds_high[s] for s in steps], color="tab:blue",
                        alpha=0.18, linewidth=0, label="95% interval (Wilson)")
    if greedy:
        gx, gy = _xy(greedy)
        ax.plot(gx, gy, marker="s", markersize=3.5, linewidth=1.4, linestyle="--", color="tab:orange",
                label="greedy (most likely action)", zorder=3, clip_on=False)
    if memory:
        mx, my = _xy(memory)
        ax.plot(mx, my, marker="^", markersize=3.5, linewidth=1.2, linestyle=":", color="tab:green",
                label="greedy with a memory of moves tried", zorder=3, clip_on=False)
    if deployable_step is not None and deployable_step in set(x):
        ax.plot([deployable_step], [y[list(x).index(deployable_step)]], marker="*", markersize=16, color="tab:red",
                linestyle="none", label="deployable checkpoint", zorder=4, clip_on=False)
    ax.set_title(title)
    ax.set_xlabel("env steps")
    ax.set_ylabel("success rate from rho_0")
    ax.set_ylim(0.0, 1.05)
    ax.grid(True, alpha=0.3)
    ax.xaxis.set_major_formatter(env_steps_formatter())
    ax.legend(loc="lower right", fontsize=9, frameon=True)
    fig.subplots_adjust(left=0.11, right=0.97, bottom=0.12, top=0.92)  # fixed margins: tight_layout draws it twice
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()
