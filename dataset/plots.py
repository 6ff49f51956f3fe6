"""Plots of the dataset layer's files (``rig dataset inspect --plot``)."""

from __future__ import annotations

import os

import numpy as np

from dataset.episode import Episode


def plot_episode(ep: Episode, out: str | os.PathLike[str]) -> None:
    """A PNG of an episode: the LED region's luma with the sync edges, the labels (each
    sensor and the valid mean) and the filtered force difference, over video time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = ep.t_video_s
    b = ep.arrays.get("led_brightness")
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    ax = axes[0]
    if b is not None:
        ax.plot(t, b, lw=0.8, color="g")
    for key, style in (("led_on_video_s", "--"), ("led_off_video_s", ":")):
        x = ep.sync.get(key)
        if x is not None:
            for a in axes:
                a.axvline(x, color="k", ls=style, lw=0.8)
    ax.set_ylabel("LED region luma")
    ax.set_title(f"{ep.path.name}: sync {ep.sync.get('mode')}, drift "
                 f"{ep.sync.get('drift_ppm', 0):+.1f} ppm")
    u = ep.label_units
    for i, name in enumerate(("left", "right")):
        axes[1].plot(t, ep.force_N[:, i], lw=0.8, label=name)
    valid_mean = np.where(ep.valid, ep.force_mean_N, np.nan)
    axes[1].plot(t, valid_mean, lw=1.0, color="k", label="mean (valid)")
    axes[1].set_ylabel(f"force [{u}]")
    axes[1].legend(loc="upper right", fontsize=8)
    axes[2].plot(t, ep.dforce_N, lw=0.8, color="tab:purple")
    axes[2].set_ylabel(f"filtered dforce [{u}/frame]")
    axes[2].set_xlabel("video time [s]")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
