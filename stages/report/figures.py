"""Report figures as PNG bytes (matplotlib, Agg backend — no display needed).

Each function takes plain arrays / DataFrames and returns PNG bytes, so the
report stage and `pipeline report` render the same figures from the same
tables.  Colours follow the paper: ground truth red, Causation green,
Correlation blue (Fig. 7); in the risk-score figure (Fig. 8) each object has
its own colour, shared by its box and its bar, and the no-intervention Go
score is a black horizontal line.

Boxes arrive in source px; ``scale`` (2,) maps them to the pixels of the image
shown (the perception-size frame).
"""
from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from schemas import evaluation as EV  # noqa: E402

GT_COLOR = "red"
CAUSATION_COLOR = "green"
CORRELATION_COLOR = "blue"
METHOD_COLORS = {"causation": CAUSATION_COLOR, "causation_placebo": "limegreen", "correlation": CORRELATION_COLOR,
                 "correlation_mean": "lightskyblue", "random": "gray", "nearest": "orange", "largest_box": "brown",
                 "hole_volume": "purple"}


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _draw_box(ax, box, scale, color, label=None, lw=2.0, ls="-"):
    x1, y1, x2, y2 = np.asarray(box, dtype=float) * np.array([scale[0], scale[1], scale[0], scale[1]])
    if not np.all(np.isfinite([x1, y1, x2, y2])):
        return
    ax.add_patch(Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, edgecolor=color, linewidth=lw, linestyle=ls))
    if label:
        ax.text(x1, y1 - 2, label, color="white", fontsize=7, va="bottom",
                bbox=dict(facecolor=color, alpha=0.7, pad=1, edgecolor="none"))


def risk_score_figure(image: np.ndarray, scale, track_ids, boxes, go_removed, go_baseline: float,
                      gt_box=None, title: str = "") -> bytes:
    """Paper Fig. 8: the frame with every object's box, and their risk scores as bars.

    image (H, W, 3) uint8; boxes (N, 4) source px; go_removed (N,) = risk scores.
    """
    fig, (ax_img, ax_bar) = plt.subplots(1, 2, figsize=(10, 3.4), gridspec_kw={"width_ratios": [1.8, 1]})
    ax_img.imshow(image)
    ax_img.set_axis_off()
    colors = plt.cm.tab20(np.arange(max(len(track_ids), 1)) % 20)
    for k, (tid, box) in enumerate(zip(track_ids, boxes)):
        _draw_box(ax_img, box, scale, colors[k], label=str(int(tid)), lw=1.5)
    if gt_box is not None:
        _draw_box(ax_img, gt_box, scale, GT_COLOR, lw=1.0, ls="--")
    ax_img.set_title(title, fontsize=8)
    x = np.arange(len(track_ids))
    ax_bar.bar(x, go_removed, color=colors[: len(track_ids)])
    ax_bar.axhline(go_baseline, color="black", linewidth=1.5, label="Go, no intervention")
    ax_bar.set_xticks(x, [str(int(t)) for t in track_ids], fontsize=7, rotation=90)
    ax_bar.set_ylim(0, 1)
    ax_bar.set_ylabel("risk score = P(go | object removed)", fontsize=7)
    ax_bar.set_xlabel("track id", fontsize=7)
    ax_bar.legend(fontsize=7, loc="upper right")
    return _png(fig)


def picks_figure(image: np.ndarray, scale, gt_box, causation_box, correlation_box, title: str = "") -> bytes:
    """Paper Fig. 7: ground truth (red), Causation pick (green), Correlation pick (blue)."""
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    ax.imshow(image)
    ax.set_axis_off()
    _draw_box(ax, gt_box, scale, GT_COLOR, "GT", lw=2.5)
    if causation_box is not None:
        _draw_box(ax, causation_box, scale, CAUSATION_COLOR, "Causation", lw=2.0)
    if correlation_box is not None:
        _draw_box(ax, correlation_box, scale, CORRELATION_COLOR, "Correlation", lw=1.5, ls="--")
    ax.set_title(title, fontsize=8)
    return _png(fig)


def accuracy_curves_figure(curves, thresholds_col=EV.COL_THRESHOLD, accuracy_col=EV.COL_ACCURACY,
                           method_col=EV.COL_METHOD, scenario_col=EV.COL_SCENARIO, ceiling_col=EV.COL_CEILING) -> bytes:
    """Per-scenario accuracy vs IoU threshold, one line per method (from DROID_CURVE_TABLE)."""
    scenarios = list(dict.fromkeys(curves[scenario_col]))
    n = max(len(scenarios), 1)
    fig, axes = plt.subplots(1, n, figsize=(3.0 * n, 2.8), squeeze=False, sharey=True)
    for ax, scenario in zip(axes[0], scenarios):
        sub = curves[curves[scenario_col] == scenario]
        for method, g in sub.groupby(method_col, sort=False):
            g = g.sort_values(thresholds_col)
            ax.plot(g[thresholds_col], g[accuracy_col], marker="o", markersize=3,
                    color=METHOD_COLORS.get(method), label=method)
        if ceiling_col in sub.columns and len(sub):
            g = sub.drop_duplicates(thresholds_col).sort_values(thresholds_col)
            ax.plot(g[thresholds_col], g[ceiling_col], color="black", ls="--", lw=1, label="perception ceiling")
        ax.set_title(scenario if len(sub) and sub[accuracy_col].notna().any() else f"{scenario} (n = 0)", fontsize=9)
        ax.set_xlabel("IoU threshold", fontsize=8)
        ax.set_xlim(0.48, 0.97)
        ax.set_ylim(0, 1)
    axes[0][0].set_ylabel("accuracy", fontsize=8)
    handles, labels = max((ax.get_legend_handles_labels() for ax in axes[0]), key=lambda hl: len(hl[0]))
    if handles:
        fig.legend(handles, labels, fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    return _png(fig)


def pr_curves_figure(p_go, p_stop, response) -> bytes:
    """Response precision-recall curves for Go and Stop (per window), AP in the legend."""
    from sklearn.metrics import precision_recall_curve

    from stages.metrics.response import average_precision

    response = np.asarray(response)
    keep = response >= 0
    fig, ax = plt.subplots(figsize=(4, 3.2))
    for name, scores, cls in (("Go", np.asarray(p_go), 0), ("Stop", np.asarray(p_stop), 1)):
        positive = response[keep] == cls
        if positive.any():
            precision, recall, _ = precision_recall_curve(positive, scores[keep])
            ax.step(recall, precision, where="post",
                    label=f"{name} (AP {average_precision(scores[keep], positive):.3f})")
    ax.set_xlabel("recall", fontsize=8)
    ax.set_ylabel("precision", fontsize=8)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=7)
    ax.set_title("Response PR (Test1)", fontsize=9)
    return _png(fig)


def confusion_figure(matrix: np.ndarray, labels, title: str) -> bytes:
    """Row-normalised confusion matrix with counts in the cells (rows = truth)."""
    matrix = np.asarray(matrix, dtype=float)
    rows = matrix.sum(axis=1, keepdims=True)
    norm = np.divide(matrix, rows, out=np.zeros_like(matrix), where=rows > 0)
    size = 2.2 + 0.35 * len(labels)
    fig, ax = plt.subplots(figsize=(size, size))
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(labels)), labels, rotation=90, fontsize=7)
    ax.set_yticks(range(len(labels)), labels, fontsize=7)
    ax.set_xlabel("predicted", fontsize=8)
    ax.set_ylabel("true", fontsize=8)
    for i in range(matrix.shape[0]):
        for j in range(matrix.shape[1]):
            if matrix[i, j]:
                ax.text(j, i, int(matrix[i, j]), ha="center", va="center", fontsize=6,
                        color="white" if norm[i, j] > 0.5 else "black")
    ax.set_title(title, fontsize=9)
    return _png(fig)
