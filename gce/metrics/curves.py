"""mAP curves against IoU, rotation and translation thresholds, as the NOCS plots draw them.

NOCS_CVPR2019 ``utils.py`` (``plot_mAP``) and AG-Pose's ``housecat6d_eval_utils.py`` plot the AP
of every class and the mean on a dense grid: IoU 0–1, rotation 0–60° (translation threshold
100 cm) and translation 0–10 cm (rotation threshold 360°). The data comes from
:class:`gce.metrics.evaluate.Curves`. Figures are drawn with matplotlib's object API
(``Figure`` + its Agg canvas), which needs no display and leaves pyplot's global backend alone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from gce.metrics.evaluate import EvaluationResult


def plot_curves(result: EvaluationResult, out_dir: str | Path, suffix: str = "") -> list[Path]:
    """Write ``curve_iou{suffix}.png``, ``curve_rotation{suffix}.png``, ``curve_translation...``.

    Args:
        result: An evaluation computed with ``curves=True``.
        out_dir: Output folder (created).
        suffix: Appended to the file stems.

    Returns:
        The written paths.

    Raises:
        ValueError: ``result`` has no curves.
    """
    if result.curves is None:
        raise ValueError("evaluate with curves=True to plot curves")
    curves = result.curves
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    panels = (
        ("iou", "3D IoU threshold", np.asarray(curves.iou_thresholds), curves.iou_ap),
        (
            "rotation",
            "rotation threshold (degrees)",
            np.asarray(curves.degrees),
            curves.rotation_ap,
        ),
        (
            "translation",
            "translation threshold (cm)",
            np.asarray(curves.shifts_cm),
            curves.translation_ap,
        ),
    )
    paths = []
    for name, label, x, ap in panels:
        figure = Figure(figsize=(5, 4), dpi=100)
        axes = figure.add_subplot()
        for row, cls in enumerate(result.classes):
            axes.plot(x, ap[row] * 100, linewidth=1, alpha=0.7, label=cls)
        axes.plot(x, ap[-1] * 100, color="black", linewidth=2.5, label="mean")
        axes.set_xlabel(label)
        axes.set_ylabel("AP (%)")
        axes.set_ylim(0, 100)
        axes.set_xlim(x[0], x[-1])
        axes.grid(alpha=0.3)
        axes.set_title(f"{result.protocol.name}, IoU {result.iou_variant}", fontsize=10)
        axes.legend(fontsize=6, loc="best")
        figure.tight_layout()
        path = out_dir / f"curve_{name}{suffix}.png"
        figure.savefig(path)
        paths.append(path)
    return paths
