"""Draw the README's pipeline figure: the four stages of ``gce fit`` and what flows between them.

Paper §3 (Fig. 2): stage 1 fits the deep linear shape model on CAD models (§3.2), the semantic
prototypes lift image-encoder features onto its points (§3.2), stage 2 regresses shape codes
from partial clouds (§3.2), and the pose network (§3.3-3.5) fuses the reconstructed semantic
shape with the keypoint features. Run ``python tools/make_pipeline_figure.py`` to regenerate
``docs/pipeline.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

STAGES = (
    ("shape_stage1", "deep linear shape model\nc^k + 5 basis vectors\non CAD models (§3.2)"),
    ("prototypes", "8 renders -> image encoder\n-> back-project, kNN\n-> c_sem^k (§3.2)"),
    ("shape_stage2", "PointNet++ regressor\npartial cloud -> codes\n(L1 + chamfer, §3.2)"),
    ("pose", "keypoints + GAFA\n+ GCE fusion -> NOCS,\nR, t, s (§3.3-3.5)"),
)
ARTIFACTS = ("shape model,\ncodes", "semantic\nprototypes", "regressors", "network,\nresults")
INPUTS = (
    "CAD models",
    "CAD models +\nimage encoder",
    "RGB-D crops\n(train split)",
    "RGB-D frames,\nmasks",
)


def draw(out: Path) -> None:
    """Write the figure to ``out`` (PNG)."""
    fig, ax = plt.subplots(figsize=(12, 3.6), dpi=120)
    ax.set_xlim(0, 12)
    ax.set_ylim(0, 3.6)
    ax.axis("off")
    width, height, gap = 2.5, 1.3, 0.55
    for i, (name, body) in enumerate(STAGES):
        x = 0.3 + i * (width + gap)
        ax.add_patch(
            FancyBboxPatch(
                (x, 1.2),
                width,
                height,
                boxstyle="round,pad=0.05",
                facecolor="#dbe9f6" if name != "pose" else "#fde2c8",
                edgecolor="#33485e",
            )
        )
        ax.text(x + width / 2, 1.2 + height - 0.22, name, ha="center", weight="bold", size=10)
        ax.text(x + width / 2, 1.2 + height / 2 - 0.18, body, ha="center", va="center", size=8)
        ax.text(x + width / 2, 3.3, INPUTS[i], ha="center", va="center", size=8, color="#555")
        ax.add_patch(
            FancyArrowPatch(
                (x + width / 2, 3.0), (x + width / 2, 2.6), arrowstyle="-|>", mutation_scale=10
            )
        )
        ax.text(x + width / 2, 0.55, ARTIFACTS[i], ha="center", va="center", size=8, style="italic")
        ax.add_patch(
            FancyArrowPatch(
                (x + width / 2, 1.15), (x + width / 2, 0.85), arrowstyle="-|>", mutation_scale=10
            )
        )
        if i + 1 < len(STAGES):
            ax.add_patch(
                FancyArrowPatch(
                    (x + width + 0.05, 1.85),
                    (x + width + gap - 0.05, 1.85),
                    arrowstyle="-|>",
                    mutation_scale=14,
                )
            )
    ax.text(
        6.0,
        0.1,
        "every artifact lives in a content-addressed store: a stage reruns only when its "
        "config, inputs or data change",
        ha="center",
        size=8,
        color="#333",
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)


def main() -> None:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/pipeline.png"))
    draw(parser.parse_args().out)


if __name__ == "__main__":
    main()
