"""Learning curves: one run's (`curve.png`) and the table's per-env figures, on one axis style.

Env steps print as a person reads them (200k, 1.2M), the solved threshold where an env
has one is a dotted line, and reference values (the paper's) are dashed.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ceril_jax.run_folder import atomic_write

# Solved thresholds (gymnasium's reward_threshold; MountainCar-v0 is solved at -110).
SOLVED = {"cartpole": 475.0, "mountaincar": -110.0}


def format_steps(x: float, _pos=None) -> str:
    """Env steps as a person reads them: 0, 500, 200k, 1.2M."""
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:.1f}".rstrip("0").rstrip(".") + suffix
    return f"{x:.0f}"


def curves_figure(path: Path, title: str, curves: list[dict], env: str | None = None, size=(6.4, 4.0)) -> None:
    """Write a PNG of evaluation return against env steps. Each curve: `x` [n], `y`
    [seeds, n] (mean line, min-max band when several seeds; or `band` [2, n] given),
    `label`, and optionally `reference` (a dashed line in the curve's colour)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    fig, ax = plt.subplots(figsize=size, dpi=120)
    references = False
    for i, curve in enumerate(curves):
        colour = f"C{i}"
        y = np.atleast_2d(curve["y"]) if curve.get("y") is not None else None
        if y is not None and y.size:
            ax.plot(curve["x"], y.mean(axis=0), color=colour, marker="o", markersize=2.5, label=curve["label"])
            low, high = curve["band"] if "band" in curve else (y.min(axis=0), y.max(axis=0))
            ax.fill_between(curve["x"], low, high, color=colour, alpha=0.15, linewidth=0)
        if curve.get("reference") is not None:
            has_data = y is not None and y.size
            label = None if has_data else f"{curve['label']}: the paper's value only"
            ax.axhline(curve["reference"], color=colour, linestyle="--", linewidth=1, label=label)
            references = True
    if env in SOLVED:
        ax.axhline(SOLVED[env], color="black", linestyle=":", linewidth=1, label=f"solved ({SOLVED[env]:g})")
    if references:
        ax.plot([], [], color="grey", linestyle="--", linewidth=1, label="paper, Table 1 (best)")
    ax.xaxis.set_major_formatter(FuncFormatter(format_steps))
    ax.set_xlabel("env steps")
    ax.set_ylabel("evaluation return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")
    write_png(fig, path)


def write_png(fig, path: Path) -> None:
    """Lay out `fig`, write it to `path` as a PNG atomically, and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write(path, buf.getvalue())


def run_curve(evals: list[dict], path: Path, env: str, title: str) -> None:
    """One run's evaluations: mean return, +- its std over the evaluation episodes."""
    x = np.array([e["env_steps"] for e in evals])
    m = np.array([e["mean_return"] for e in evals])
    s = np.array([e["std_return"] for e in evals])
    curve = {"x": x, "y": m[None], "band": (m - s, m + s), "label": "mean +- std over evaluation episodes"}
    curves_figure(path, title, [curve] if evals else [], env=env, size=(5.0, 3.2))


def profile_figure(path: Path, thresholds, curves: list[tuple[str, np.ndarray]], envs: list[str]) -> None:
    """rliable's performance profile: per curve (label, [thresholds] fractions), the
    fraction of runs whose normalised final return exceeds each threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for i, (label, fractions) in enumerate(curves):
        ax.plot(thresholds, fractions, color=f"C{i % 10}", linestyle="-" if i < 10 else "--", label=label)
    ax.axvline(1.0, color="grey", linestyle=":", linewidth=1, label="the paper's best entry")
    ax.set_xlabel("normalised final return (0: random policy, 1: the paper's best entry)")
    ax.set_ylabel("fraction of runs above")
    ax.set_title(f"performance profile over {', '.join(envs)}")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="lower left")
    write_png(fig, path)
