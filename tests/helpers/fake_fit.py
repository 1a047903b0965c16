"""``gce fit`` over the counting fake stages, as a process: ``python fake_fit.py RECIPE ...``.

Stands in for ``python -m gce fit`` where a test launches real processes (a sweep through
submitit's local executor): the fake plugins and stages of :mod:`helpers.fake_stages` are
installed as the ``fake_stage_recipe`` fixture does, from ``FAKE_STAGES_DATA`` (the data
folder), ``FAKE_STAGES_INTERRUPT`` (comma-separated ``pose.epochs`` values that get
"preempted" once) and ``FAKE_STAGES_BLOCK`` (values that train until a signal stops them).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/, for `helpers`


def main(argv: list[str]) -> int:
    """Install the fakes, then run ``gce fit argv...``."""
    from conftest import FAKE_ENTRIES

    from gce import cli, registry
    from gce.config import recipe
    from gce.pipeline import runner
    from helpers import fake_stages

    fake = registry.Registry(entries=FAKE_ENTRIES, autoload=True)
    recipe.get_registry = lambda enabled=(): fake
    runner.STAGES = {
        "shape_stage1": "helpers.fake_stages:FakeStage1",
        "pose": "helpers.fake_stages:FakePose",
    }
    fake_stages.DATA["root"] = Path(os.environ["FAKE_STAGES_DATA"])
    for key in ("interrupt", "block"):
        values = os.environ.get(f"FAKE_STAGES_{key.upper()}", "")
        fake_stages.DATA[key] = {int(v) for v in values.split(",") if v}
    return cli.main(["fit", *argv])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
