"""Draw docs/architecture.png: gce's packages in their layers and the imports between them.

The layers come from the table in docs/architecture.md and the arrows from the code itself (every
``gce`` import, lazy ones included), so the picture shows what the code does, not what it should
do; ``tests/test_architecture.py`` checks that no arrow points upwards. Run
``python tools/make_architecture_figure.py`` after moving or adding a package.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from test_architecture import imported_modules, module_name, read_layers, top_level  # noqa: E402


def package_edges() -> set[tuple[str, str]]:
    """``(importer, imported)`` pairs of top-level names, self-imports left out."""
    edges = set()
    for path in (REPO / "gce").rglob("*.py"):
        source = top_level(module_name(path))
        for _, target in imported_modules(path):
            name = top_level(target)
            if name not in {source, "__version__"}:
                edges.add((source, name))
    return edges


def draw(out: Path) -> None:
    layers = read_layers()
    rows: dict[int, list[str]] = defaultdict(list)
    for name, layer in sorted(layers.items()):
        rows[layer].append(name)
    width, height = 2.1, 0.55
    position = {}
    fig, ax = plt.subplots(figsize=(15, 10))
    for layer, names in rows.items():
        y = (layer - 1) * 1.3
        ax.text(-1.6, y, f"layer {layer}", va="center", fontsize=10, color="0.35")
        for i, name in enumerate(names):
            x = i * (width + 0.35)
            position[name] = (x, y)
            ax.add_patch(
                FancyBboxPatch(
                    (x - width / 2, y - height / 2),
                    width,
                    height,
                    boxstyle="round,pad=0.05",
                    facecolor=plt.cm.Pastel1((layer - 1) % 9),
                    edgecolor="0.3",
                )
            )
            ax.text(x, y, name, ha="center", va="center", fontsize=10)
    for source, target in sorted(package_edges()):
        if source not in position or target not in position:
            continue
        (x0, y0), (x1, y1) = position[source], position[target]
        upward = layers[target] > layers[source]
        ax.add_patch(
            FancyArrowPatch(
                (x0, y0 - height / 2),
                (x1, y1 + height / 2),
                arrowstyle="-|>",
                mutation_scale=8,
                color="red" if upward else "0.55",
                linewidth=1.4 if upward else 0.6,
                connectionstyle="arc3,rad=0.08",
            )
        )
    ax.set_xlim(-2.2, max(x for x, _ in position.values()) + width)
    ax.set_ylim(-1, (max(rows) - 1) * 1.3 + 1)
    ax.axis("off")
    ax.set_title("gce packages by layer (lowest at the bottom); arrows: imports", fontsize=12)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "architecture.png")
    draw(parser.parse_args().out)


if __name__ == "__main__":
    main()
