"""Time the light verbs (`gce --help`, `gce config`, `gce plugins`) as a user runs them.

Each command runs as a fresh subprocess (``python -m gce ...``, so the interpreter start and
every import count), ``--repeat`` times after one untimed warm-up run (the OS file cache),
and the median wall time is reported, next to ``import torch`` alone for scale. The JSON
records the machine, its load average before and after, the Python and the plugins
installed, since on a shared machine the load moves every number.

Usage::

    python tools/bench_light_verbs.py                      # docs/benchmarks/light-verbs.json
    python tools/bench_light_verbs.py --repeat 9 --out /tmp/light.json
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
COMMANDS: dict[str, list[str]] = {
    "import torch": ["-c", "import torch"],
    "gce --help": ["-m", "gce", "--help"],
    "gce config recipes/synthcat.yaml": ["-m", "gce", "config", "recipes/synthcat.yaml"],
    "gce config recipes/housecat.yaml": ["-m", "gce", "config", "recipes/housecat.yaml"],
    "gce plugins": ["-m", "gce", "plugins"],
}
TARGET_S = 2.0
"""The goal for ``gce config`` and ``gce plugins`` on the development machine."""


def cpu_name() -> str:
    """The CPU model from ``/proc/cpuinfo`` (or what ``platform`` knows)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def time_command(args: list[str], repeat: int) -> list[float]:
    """Wall seconds of ``repeat`` runs of ``python ARGS`` (after one warm-up run)."""
    times = []
    for index in range(repeat + 1):
        start = time.perf_counter()
        subprocess.run(
            [sys.executable, *args], cwd=REPO, check=True, capture_output=True, text=True
        )
        if index:
            times.append(time.perf_counter() - start)
    return times


def third_party_plugins() -> list[str]:
    """``name version`` of installed distributions that declare gce entry points."""
    found = set()
    for group in ("gce.encoders", "gce.fusions", "gce.priors", "gce.datasets"):
        for entry_point in metadata.entry_points(group=group):
            dist = entry_point.dist
            if dist is not None and dist.metadata["Name"] != "gce":
                found.add(f"{dist.metadata['Name']} {dist.version}")
    return sorted(found)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="timed runs per command")
    parser.add_argument(
        "--out", type=Path, default=REPO / "docs" / "benchmarks" / "light-verbs.json"
    )
    args = parser.parse_args(argv)
    load_before = os.getloadavg()
    results = {}
    for name, command in COMMANDS.items():
        times = time_command(command, args.repeat)
        results[name] = {
            "median_s": round(statistics.median(times), 3),
            "min_s": round(min(times), 3),
            "runs_s": [round(t, 3) for t in times],
        }
        print(f"{name:40s} median {results[name]['median_s']:.2f} s", file=sys.stderr)
    report = {
        "what": "wall time of fresh `python -m gce ...` subprocesses (interpreter start and all "
        f"imports included): median of {args.repeat} runs after one warm-up",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {
            "cpu": cpu_name(),
            "cores": os.cpu_count(),
            "load_average_before": [round(x, 2) for x in load_before],
            "load_average_after": [round(x, 2) for x in os.getloadavg()],
            "platform": platform.platform(),
            "python": platform.python_version(),
        },
        "gce": metadata.version("gce"),
        "third_party_plugins": third_party_plugins(),
        "target_s": TARGET_S,
        "results": results,
        "meets_target": {
            name: result["median_s"] < TARGET_S
            for name, result in results.items()
            if name.startswith(("gce config", "gce plugins"))
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
