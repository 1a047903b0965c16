"""Stage-2 quality check on a small SynthCat: reconstruction from partial clouds vs the prototype.

Generates a SynthCat dataset (3 categories by default), runs ``gce fit`` with
``stages: [shape_stage1, shape_stage2]`` and writes the stage-2 report numbers (chamfer ×10⁻³,
NOCS space, val split = training instances in new views) with the settings and wall times to
``docs/benchmarks/shape-stage2-cpu-<date>.json``. The check passes when stage 2 beats
the prototype alone.

    python tools/bench_shape_stage2.py [--work DIR] [--epochs 30] [--stage1-epochs 300]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import tempfile
import time
from pathlib import Path

RECIPE = """
stages: [shape_stage1, shape_stage2]
paths: {{runs: {runs}}}
trainer: {{accelerator: cpu, devices: 1, enable_progress_bar: false, log_every_n_steps: 5}}
data: {{name: synthcat, root: {root}, num_workers: 0, num_points: {points}, model_points: 256,
        image_size: 56, eval_batch_size: 16}}
shape_stage1:
  num_points: {shape_points}
  dense_points: 3000
  epochs: {stage1_epochs}
  phase_max_epochs: {phase_cap}
  batch_size: 64
shape_stage2:
  epochs: {epochs}
  batch_size: 8
  shared_encoder: {shared}
"""


def main() -> int:
    """Run the benchmark; print and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=None, help="work dir (default: a temp dir)")
    parser.add_argument("--categories", default="box,bottle,cup")
    parser.add_argument("--scenes", type=int, default=6)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--instances", type=int, default=4)
    parser.add_argument("--points", type=int, default=512, help="observed points per sample")
    parser.add_argument("--shape-points", type=int, default=512, help="I, prototype points")
    parser.add_argument("--stage1-epochs", type=int, default=300)
    parser.add_argument("--epochs", type=int, default=30, help="stage-2 epochs (paper: 30)")
    parser.add_argument("--shared", action="store_true", help="one encoder for all categories")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    os.environ.setdefault("WANDB_MODE", "disabled")
    from gce.cli import main as gce_main
    from gce.data.synthcat import generate

    work = args.work or Path(tempfile.mkdtemp(prefix="gce-stage2-"))
    root = work / "synthcat"
    start = time.perf_counter()
    generate(
        root,
        scenes=args.scenes,
        frames_per_scene=args.frames,
        instances_per_category=args.instances,
        heldout_per_category=1,
        seed=0,
        size=(320, 240),
        categories=args.categories.split(","),
        val_scenes=2,
        test_scenes=1,
        objects_per_scene=(4, 6),
    )
    generated = time.perf_counter() - start
    recipe = work / "stage2_bench.yaml"
    recipe.write_text(
        RECIPE.format(
            runs=work / "runs",
            root=root,
            points=args.points,
            shape_points=args.shape_points,
            stage1_epochs=args.stage1_epochs,
            phase_cap=max(args.stage1_epochs // 7, 1),
            epochs=args.epochs,
            shared=str(args.shared).lower(),
        )
    )
    start = time.perf_counter()
    code = gce_main(["fit", str(recipe)])
    fitted = time.perf_counter() - start
    if code:
        return code
    from gce.config.recipe import load_recipe
    from gce.pipeline.runner import Pipeline

    pipeline = Pipeline(load_recipe(recipe))
    records = {}
    for stage in ("shape_stage1", "shape_stage2"):
        artifact = pipeline.artifact(stage)  # this recipe's (the store may hold others)
        assert artifact is not None
        records[stage] = artifact.record()
    s2 = records["shape_stage2"]
    result = {
        "benchmark": "shape_stage2 reconstruction from partial clouds vs prototype",
        "date": dt.date.today().isoformat(),
        "machine": platform.platform(),
        "cpu_count": os.cpu_count(),
        "settings": vars(args) | {"work": str(work), "out": None},
        "metric": "chamfer x1e-3, squared two-way mean, NOCS space, val split, mean over "
        "categories",
        "stage1_training_chamfer_x1e-3": records["shape_stage1"]["chamfer_x1e-3"],
        "stage2_chamfer_x1e-3": s2["stage2_chamfer_x1e-3"],
        "prototype_chamfer_x1e-3": s2["prototype_chamfer_x1e-3"],
        "stage2_average_x1e-3": s2["stage2_average_x1e-3"],
        "prototype_average_x1e-3": s2["prototype_average_x1e-3"],
        "beats_prototype": s2["stage2_average_x1e-3"] < s2["prototype_average_x1e-3"],
        "seconds": {"generate": round(generated, 1), "fit_both_stages": round(fitted, 1)},
    }
    out = args.out or Path("docs/benchmarks") / f"shape-stage2-cpu-{result['date']}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
