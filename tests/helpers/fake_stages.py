"""Two fake pipeline stages that count their runs, for tests of the pipeline itself.

They stand in for ``shape_stage1`` and ``pose`` and read their typed recipe sections, so the
tests vary real recipe keys (``shape_stage1.seed``, ``pose.epochs``). The data folder and a
failure switch are module globals the tests set.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from gce.pipeline.runner import Stage, StageContext

DATA: dict[str, Any] = {"root": None, "fail": set()}


class _Counting(Stage):
    def config(self) -> Any:
        return getattr(self.loaded.recipe, self.name)

    def data_paths(self) -> list[Path]:
        return [Path(DATA["root"])]

    def run(self, context: StageContext) -> dict[str, Any]:
        log = Path(DATA["root"]).parent / "runs.log"
        with log.open("a") as handle:
            handle.write(f"{self.name}\n")
        if self.name in DATA["fail"]:
            (context.artifact_dir / "partial.bin").write_bytes(b"half")
            raise RuntimeError("stage failed midway")
        payload = {"seed": context.seed, "inputs": {k: v.hash for k, v in context.inputs.items()}}
        (context.artifact_dir / "out.json").write_text(json.dumps(payload))
        return {"metric": 1.5}


class FakeStage1(_Counting):
    name = "shape_stage1"


class FakePose(_Counting):
    name = "pose"
    consumes = ("shape_stage1",)
