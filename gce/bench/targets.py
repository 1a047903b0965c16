"""The performance targets of docs/performance.md, judged on a ``gce bench`` report.

- pose inference without the image encoder at batch 8 takes <= 180 ms per object at no more
  than the 9.1 GFLOP per object the goal was set at (0.6 of the FLOP-limited rate of the
  84.3 GFLOP/s measured then; the achieved fraction of this run's limit is in the note);
- the DataModule delivers >= 2x the samples/s a batch-36 training step consumes (its best
  worker setting against forward + loss + backward + optimizer, both on the report's clock:
  on the CPU clock only the in-process loader has a CPU-time rate, a lower bound of what two
  workers deliver on two free cores);
- a batch-36 training step stays under 8 GB (8000 MB) peak RSS;
- ``gce evaluate`` scores 2,750 images in < 10 s;
- the full network costs <= 25 GFLOPs per object (AG-Pose: ~27, 4.9 of them its
  full-resolution projection, docs/reference-behaviour.md#parameter-counts-and-flops).

They are stated for the 2-core CPU at the paper configuration; other configurations
are judged the same way and say so, except the inference time, which is judged at the paper
configuration only (its FLOP ceiling is that configuration's). A target whose measure is
missing or failed, or (quick runs) was measured at other sizes, is ``met: null``.
"""

from __future__ import annotations

from typing import Any

INFERENCE_MS_PER_OBJECT = 180.0
"""Inference goal without the image encoder, batch 8: 9.1 GFLOP at 0.6 of 84.3 GFLOP/s."""
INFERENCE_GFLOP_CEILING = 9.1
"""GFLOP per object the inference goal allows: the count it was set at (time must not be bought
with extra FLOPs)."""
AGPOSE_TRAINABLE_PARAMETERS = 11.4e6
"""AG-Pose (DINOv2, HouseCat6D) trainable parameters (see the module docstring)."""
AGPOSE_GFLOP_PER_OBJECT = 27.0
"""AG-Pose GFLOPs per object, 4.9 of them the full-resolution projection."""


def _find(rows: list[dict[str, Any]] | None, **match: Any) -> dict[str, Any] | None:
    for row in rows or []:
        if all(row.get(k) == v for k, v in match.items()) and "error" not in row:
            return row
    return None


def _target(name: str, goal: str, measured: float | None, met: bool | None, note: str) -> dict:
    return {"target": name, "goal": goal, "measured": measured, "met": met, "note": note}


def check_targets(report: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per target: ``target``, ``goal``, ``measured``, ``met`` (bool or None), ``note``."""
    quick = bool(report.get("options", {}).get("quick"))
    scope = "" if report.get("config") == "paper" else f" (at config {report.get('config')})"
    rows = []

    bare = _find(report.get("inference"), batch=8, with_image_encoder=False)
    ms = bare["ms_per_object"] if bare else None
    flops_ok = bare is not None and bare["gflop_per_object"] <= INFERENCE_GFLOP_CEILING
    rows.append(
        _target(
            "inference w/o image encoder, batch 8 (ms per object)",
            f"<= {INFERENCE_MS_PER_OBJECT:.0f}",
            ms,
            None if ms is None or quick or scope else ms <= INFERENCE_MS_PER_OBJECT and flops_ok,
            (
                f"{bare['gflop_per_object']:.2f} GFLOP per object (ceiling "
                f"{INFERENCE_GFLOP_CEILING}); {bare['ratio_to_limit']:.2f} of the FLOP limit "
                f"{bare['achieved_gflops'] / bare['ratio_to_limit']:.1f} GFLOP/s (goal 0.6), "
                f"best run {bare['ratio_to_limit_best_run']:.2f}{scope}"
                if bare
                else "not measured"
            ),
        )
    )

    step = _find(report.get("train_step"), batch=36)
    clock = report.get("options", {}).get("clock", "wall")
    loaders = [r for r in report.get("datamodule") or [] if "error" not in r]
    loaders = [r for r in loaders if r.get("clock", "wall") == clock]  # one clock on both sides
    best: Any = max(loaders, key=lambda r: r["samples_per_s"]) if loaders else None
    factor = best["samples_per_s"] / step["samples_per_s"] if best and step else None
    rows.append(
        _target(
            "DataModule samples/s / batch-36 training-step samples/s",
            ">= 2.0",
            factor,
            None if factor is None or quick else factor >= 2.0,
            (
                f"loader {best['samples_per_s']:.1f}/s ({best['workers']} workers) vs step "
                f"{step['samples_per_s']:.2f}/s, {clock} clock{scope}"
                if factor is not None and step is not None
                else "not measured"
            ),
        )
    )

    memory = report.get("memory_summary") or {}
    if memory.get("runs"):
        rss = memory["median_peak_rss_mb"]
        note = (
            f"median of {memory['runs']} isolated spawned runs, spread {memory['spread_mb']:.0f} "
            f"MB{scope}"
        )
    else:
        rss = step["peak_rss_mb"] if step else None
        note = f"{report.get('rss_method', '')}{scope}" if step else "not measured"
    rows.append(
        _target(
            "batch-36 training step peak RSS (MB)",
            "< 8000",
            rss,
            None if rss is None else rss < 8000,
            note,
        )
    )

    evaluate: Any = report.get("evaluate")
    ok = evaluate is not None and "error" not in evaluate
    seconds = evaluate["seconds"] if ok else None
    full = ok and evaluate["images"] == 2750
    rows.append(
        _target(
            "gce evaluate, 2,750 images (s)",
            "< 10",
            seconds,
            (seconds < 10) if full and seconds is not None else None,
            (f"{evaluate['images']} images" if ok else "not measured")
            + ("" if full or not ok else ": not judged below 2,750"),
        )
    )

    model = report.get("model") or {}
    gflop = model.get("gflop_per_object")
    rows.append(
        _target(
            "GFLOPs per object, full network",
            "<= 25",
            gflop,
            None if gflop is None else gflop <= 25.0,
            f"AG-Pose ~{AGPOSE_GFLOP_PER_OBJECT:g}{scope}" if gflop is not None else "not measured",
        )
    )
    params = model.get("trainable_parameters")
    rows.append(
        _target(
            "trainable parameters (M), reported",
            "report",
            None if params is None else params / 1e6,
            None,
            f"AG-Pose {AGPOSE_TRAINABLE_PARAMETERS / 1e6:.1f} M{scope}",
        )
    )
    return rows
