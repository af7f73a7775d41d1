"""Figures for reports and the experimenter dashboard."""

from __future__ import annotations

import io
import math
from collections.abc import Mapping

import matplotlib

matplotlib.use("Agg")  # Headless: reports and the dashboard render without a display.

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from analysis.recognition import CHANCE  # noqa: E402
from planner.common.method import RATING_MAX, RATING_MIN  # noqa: E402


def png_bytes(fig: Figure, dpi: int = 110) -> bytes:
    """Render a figure to PNG bytes and release it."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buffer.getvalue()


def utility_bars(utilities: pd.DataFrame) -> Figure:
    """Return bars of each clip's mean rating with its 95% CI, one panel per property."""
    properties = list(dict.fromkeys(utilities["property"]))
    cols = min(2, len(properties))
    rows = math.ceil(len(properties) / cols)
    heights = [max(1.5, 0.28 * (utilities["property"] == p).sum() + 0.8) for p in properties]
    row_heights = [max(heights[i : i + cols]) for i in range(0, len(properties), cols)]
    fig, axes = plt.subplots(
        rows, cols, figsize=(11, sum(row_heights) + 0.5), squeeze=False,
        gridspec_kw={"height_ratios": row_heights},
    )
    for ax, prop in zip(axes.flat, properties, strict=False):
        part = utilities[utilities["property"] == prop].sort_values(["element", "repetitions"])
        labels = [f"{e} ×{r}" for e, r in zip(part["element"], part["repetitions"], strict=True)]
        y = np.arange(len(part))
        mean = part["mean"].to_numpy(dtype=float)
        err = np.vstack([mean - part["ci_low"].to_numpy(dtype=float),
                         part["ci_high"].to_numpy(dtype=float) - mean])
        colours = ["tab:blue" if m >= 0 else "tab:red" for m in mean]
        ax.barh(y, mean, xerr=np.clip(err, 0, None), color=colours, alpha=0.8, capsize=2)
        if "mixed_estimate" in part and part["mixed_estimate"].notna().any():
            ax.plot(part["mixed_estimate"], y, "k|", markersize=8, label="MixedLM")
        ax.set_yticks(y, labels, fontsize=8)
        ax.invert_yaxis()
        ax.axvline(0, color="grey", linewidth=0.8)
        ax.set_xlim(RATING_MIN, RATING_MAX)
        ax.set_title(prop)
    for ax in list(axes.flat)[len(properties):]:
        ax.set_visible(False)
    fig.supxlabel("utility (mean rating, 95% participant-bootstrap CI)")
    fig.tight_layout()
    return fig


def recognition_curve(rates: pd.DataFrame) -> Figure:
    """Return the recognition rate versus time ratio with Wilson and cluster 95% CIs."""
    fig, ax = plt.subplots(figsize=(6, 4))
    x = rates["time_ratio"].to_numpy(dtype=float)
    rate = rates["rate"].to_numpy(dtype=float)
    err = np.vstack([rate - rates["ci_low"].to_numpy(dtype=float),
                     rates["ci_high"].to_numpy(dtype=float) - rate])
    ax.errorbar(x, rate, yerr=err, marker="o", capsize=4,
                label="rate, Wilson CI (answers independent)")
    if {"cluster_low", "cluster_high"} <= set(rates.columns):
        # Drawn beside the Wilson bars so the two widths can be compared.
        shift = 0.04 * (float(np.ptp(x)) or 1.0)
        cluster = np.vstack([rate - rates["cluster_low"].to_numpy(dtype=float),
                             rates["cluster_high"].to_numpy(dtype=float) - rate])
        ax.errorbar(x + shift, rate, yerr=np.clip(cluster, 0, None), fmt="none", capsize=4,
                    ecolor="tab:orange", label="cluster bootstrap CI (participants)")
    ax.axhline(CHANCE, color="grey", linestyle="--", label="chance (1/8)")
    ax.set_xlabel("time ratio")
    ax.set_ylabel("recognition rate")
    ax.set_ylim(0, 1)
    ax.set_xticks(x)
    ax.legend(loc="upper left")
    fig.tight_layout()
    return fig


def confusion_heatmaps(confusions: Mapping[float, pd.DataFrame]) -> Figure:
    """Return one heatmap per time ratio: columns the property shown, rows the chosen one."""
    ratios = sorted(confusions)
    cols = min(3, len(ratios))
    rows = math.ceil(len(ratios) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.0 * rows), squeeze=False)
    vmax = max(int(m.to_numpy().max()) for m in confusions.values()) or 1
    for ax, ratio in zip(axes.flat, ratios, strict=False):
        matrix = confusions[ratio]
        ax.imshow(matrix.to_numpy(), cmap="Blues", vmin=0, vmax=vmax)
        ticks = np.arange(len(matrix.columns))
        ax.set_xticks(ticks, list(matrix.columns), rotation=60, fontsize=7)
        ax.set_yticks(np.arange(len(matrix.index)), list(matrix.index), fontsize=7)
        for (i, j), count in np.ndenumerate(matrix.to_numpy()):
            if count:
                colour = "white" if count > vmax / 2 else "black"
                ax.text(j, i, str(count), ha="center", va="center", fontsize=7, color=colour)
        ax.set_title(f"time ratio {ratio:g}")
        ax.set_xlabel("shown", fontsize=8)
        ax.set_ylabel("chosen", fontsize=8)
    for ax in list(axes.flat)[len(ratios):]:
        ax.set_visible(False)
    fig.tight_layout()
    return fig


def element_heatmap(matrix: pd.DataFrame) -> Figure:
    """Return P(chosen | element, repetitions) as a heatmap: rows clips, columns answers."""
    labels = [f"{e} ×{r}" if int(r) > 1 else str(e) for e, r in matrix.index]
    values = matrix.to_numpy(dtype=float)
    fig, ax = plt.subplots(figsize=(1.2 + 0.55 * values.shape[1],
                                    1.2 + 0.22 * max(1, values.shape[0])))
    image = ax.imshow(values, cmap="Blues", vmin=0.0, vmax=1.0, aspect="auto")
    ax.set_xticks(np.arange(values.shape[1]), list(matrix.columns), rotation=60, fontsize=7)
    ax.set_yticks(np.arange(values.shape[0]), labels, fontsize=7)
    for (i, j), rate in np.ndenumerate(values):
        if rate >= 0.05:
            # Print only visible shares; the rest would be noise on the colour.
            ax.text(j, i, f"{rate:.0%}".rstrip("%"), ha="center", va="center", fontsize=6,
                    color="white" if rate > 0.5 else "black")
    ax.set_xlabel("chosen")
    ax.set_ylabel("key element shown (repetitions)")
    fig.colorbar(image, ax=ax, fraction=0.04, label="share of answers (%)")
    fig.tight_layout()
    return fig


def analysis_figures(
    utilities: pd.DataFrame | None = None,
    rates: pd.DataFrame | None = None,
    confusions: Mapping[float, pd.DataFrame] | None = None,
) -> list[tuple[str, bytes]]:
    """Return (title, PNG) for every figure the given results support."""
    figures: list[tuple[str, bytes]] = []
    if utilities is not None and len(utilities):
        figures.append(("Utilities per key element (mean rating, 95% CI)",
                        png_bytes(utility_bars(utilities))))
    if rates is not None and len(rates):
        figures.append(("Recognition rate versus time ratio (Wilson and cluster-bootstrap "
                        "95% CIs)",
                        png_bytes(recognition_curve(rates))))
    if confusions:
        figures.append(("Confusion matrices (columns shown, rows chosen)",
                        png_bytes(confusion_heatmaps(confusions))))
    return figures


def dashboard_figures(database_url: str, slug: str) -> list[tuple[str, bytes]]:
    """Return (title, PNG bytes) figures for one study."""
    from analysis.inputs import (
        load_vocabulary,
        study_export,
        validate_ratings,
        validate_recognition,
    )
    from analysis.quality import screen
    from analysis.recognition import analyse_recognition
    from analysis.utilities import estimate_utilities

    frames, settings = study_export(database_url, slug)
    figures: list[tuple[str, bytes]] = []
    ratings = frames.get("ratings")
    if ratings is not None and len(ratings):
        clean = validate_ratings(ratings, source=f"study {slug!r} ratings")
        kept = screen(clean, settings.policy, "rating").kept
        if len(kept):
            # The dashboard is interactive, so a lighter bootstrap and no mixed model.
            table, _ = estimate_utilities(kept, n_boot=500, mixed=False)
            figures += analysis_figures(utilities=table)
    responses = frames.get("recognition")
    if responses is not None and len(responses):
        clean = validate_recognition(responses, source=f"study {slug!r} recognition")
        kept = screen(clean, settings.policy, "chosen_property").kept
        if len(kept):
            results = analyse_recognition(kept, load_vocabulary().properties, n_boot=500)
            figures += analysis_figures(rates=results.rates, confusions=results.confusions)
    return figures

