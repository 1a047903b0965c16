"""Time `make demo` as a fresh clone runs it, per stage, and collect its test metrics.

Each seed runs ``gce fit RECIPE`` (default ``recipes/synthcat.yaml``, what ``make demo`` runs)
as a fresh subprocess with no data and no artifacts: SynthCat is generated into an empty
folder (``data.root``) and every stage trains into an empty runs folder (``paths.runs``), which
is what a fresh clone does after its first install. Every output line is time-stamped on
arrival, so the stage times come from the runner's own ``[stage] running`` / ``[stage] done``
lines; the data generation is the time before the first stage starts. The metrics are the
pose stage's test metrics as it stores them (``test_metrics.json``: the demo's protocol, legacy
IoU, GT masks, test split), the numbers of the table the run prints last.

Seeds: ``--seeds 0,1,2`` sets the global ``seed`` and every stage's ``seed`` to the value, so
the spread covers the whole pipeline's randomness (data generation is deterministic and the
same for every seed).

The JSON records the commit (and whether the tree was dirty), the machine, the load average
at the start and end of every run, the wall time of every stage and of the whole run, the
metrics of every seed and their mean and sample standard deviation. Run it on an otherwise
idle machine: other processes on 2 cores stretch every figure.

Usage::

    python tools/time_demo.py --seeds 0,1,2 --out docs/benchmarks/demo-timing-cpu-DATE.json
    python tools/time_demo.py --seeds 0 --keep /tmp/demo   # keep the data and runs folders
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from gce.bench.machine import cpu_name

REPO = Path(__file__).resolve().parents[1]
STAGE_LINE = re.compile(r"^\[(?P<stage>\w+)\] (?P<event>running|done|skipped|reused)")
METRICS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm")
SEED_KEYS = ("seed", "shape_stage1.seed", "prototypes.seed", "shape_stage2.seed", "pose.seed")


def git(*args: str) -> str:
    """Output of ``git ARGS`` in the repository ('' when git fails)."""
    result = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True)
    return result.stdout.strip() if result.returncode == 0 else ""


def stage_times(lines: list[tuple[float, str]], start: float) -> dict[str, Any]:
    """Wall seconds per stage from time-stamped output lines.

    Args:
        lines: ``(seconds since start, line)`` in arrival order.
        start: Ignored offset kept for symmetry with the caller (0.0).

    Returns:
        ``{"data": s, "<stage>": s, ..., "after_last_stage": s}``: ``data`` is the time before
        the first stage starts (generation and checks), a stage runs from its ``running`` line
        to its ``done`` line, ``after_last_stage`` from the last ``done`` to the end.
    """
    times: dict[str, Any] = {}
    began: dict[str, float] = {}
    first = last_done = None
    for stamp, line in lines:
        match = STAGE_LINE.match(line.strip())
        if not match:
            continue
        stage, event = match["stage"], match["event"]
        if first is None:
            first = stamp
        if event == "running":
            began[stage] = stamp
        elif event == "done" and stage in began:
            times[stage] = round(stamp - began[stage], 2)
            last_done = stamp
        else:
            times[stage] = f"{event} (artifact existed)"
    end = lines[-1][0] if lines else start
    times = {"data": round((first if first is not None else end) - start, 2), **times}
    if last_done is not None:
        times["after_last_stage"] = round(end - last_done, 2)
    return times


def test_metrics(runs: Path) -> dict[str, float]:
    """The pose stage's test metrics (``test_metrics.json`` of its artifact), in percent."""
    found = sorted((runs / "artifacts" / "pose").glob("*/test_metrics.json"))
    if not found:
        return {}
    values = json.loads(found[-1].read_text())
    return {k: round(float(v), 2) for k, v in values.items() if v is not None}


def run_seed(seed: int, recipe: str, overrides: list[str], keep: Path | None) -> dict[str, Any]:
    """One fresh ``gce fit`` of ``recipe`` with every seed set to ``seed``."""
    root = Path(tempfile.mkdtemp(prefix=f"gce-demo-{seed}-")) if keep is None else keep
    root.mkdir(parents=True, exist_ok=True)
    data, runs = root / "synthcat", root / "runs"
    for folder in (data, runs):
        if folder.exists():
            shutil.rmtree(folder)
    args = [
        sys.executable,
        "-m",
        "gce",
        "fit",
        recipe,
        f"data.root={data}",
        f"paths.runs={runs}",
        *[f"{key}={seed}" for key in SEED_KEYS],
        *overrides,
    ]
    env = {**os.environ, "WANDB_MODE": os.environ.get("WANDB_MODE", "offline")}
    load_start = os.getloadavg()
    start = time.perf_counter()
    lines: list[tuple[float, str]] = []
    with subprocess.Popen(
        args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    ) as process:
        assert process.stdout is not None
        for line in process.stdout:
            lines.append((time.perf_counter() - start, line.rstrip("\n")))
            print(line, end="", flush=True)
        code = process.wait()
    wall = time.perf_counter() - start
    result = {
        "seed": seed,
        "command": " ".join(args[2:]),
        "exit_code": code,
        "wall_s": round(wall, 1),
        "wall_min": round(wall / 60, 2),
        "load_average_at_start": [round(x, 2) for x in load_start],
        "load_average_at_end": [round(x, 2) for x in os.getloadavg()],
        "stages_s": stage_times(lines, 0.0),
        "metrics": test_metrics(runs),
    }
    if keep is None:
        shutil.rmtree(root, ignore_errors=True)
    return result


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and sample standard deviation of the metrics and the wall time over the seeds."""
    out: dict[str, Any] = {}
    for name in (*METRICS, "wall_min"):
        values = [r["wall_min"] if name == "wall_min" else r["metrics"].get(name) for r in runs]
        values = [v for v in values if v is not None]
        if values:
            std = statistics.stdev(values) if len(values) > 1 else 0.0
            out[name] = {"mean": round(statistics.fmean(values), 2), "std": round(std, 2)}
    return out


def main() -> int:
    """Run the seeds and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--recipe", default="recipes/synthcat.yaml")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--out", default=None, help="JSON file (default docs/benchmarks/...)")
    parser.add_argument("--keep", type=Path, default=None, help="folder kept (one seed only)")
    parser.add_argument("overrides", nargs="*", help="recipe overrides for every seed")
    options = parser.parse_args()
    seeds = [int(s) for s in options.seeds.split(",")]
    if options.keep is not None and len(seeds) > 1:
        parser.error("--keep takes one seed")
    today = datetime.date.today().isoformat()
    out = Path(options.out or REPO / f"docs/benchmarks/demo-timing-cpu-{today}.json")
    report: dict[str, Any] = {
        "tool": "tools/time_demo.py",
        "recipe": options.recipe,
        "overrides": options.overrides,
        "commit": git("rev-parse", "HEAD"),
        "dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
        "machine": {
            "cpu": cpu_name(),
            "logical_cpus": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        },
        "runs": [],
    }
    for seed in seeds:
        report["runs"].append(run_seed(seed, options.recipe, options.overrides, options.keep))
        report["summary"] = summarise(report["runs"])
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=2, ensure_ascii=False) + "\n")
    print(json.dumps(report["summary"], indent=2, ensure_ascii=False))
    print(f"wrote {out}")
    return 0 if all(r["exit_code"] == 0 for r in report["runs"]) else 1


if __name__ == "__main__":
    sys.exit(main())
