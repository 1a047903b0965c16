"""Two fake pipeline stages that count their runs, for tests of the pipeline itself."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from gce.pipeline import Stage, StageContext


class _Counting(Stage):
    def config(self) -> Any:
        return getattr(self.loaded.recipe, self.name) or {}

    def data_paths(self) -> list[Path]:
        return [Path(self.config()["data"])]

    def run(self, context: StageContext) -> dict[str, Any]:
        log = Path(self.config()["data"]) / ".." / "runs.log"
        with log.open("a") as handle:
            handle.write(f"{self.name}\n")
        if self.config().get("fail"):
            (context.artifact_dir / "partial.bin").write_bytes(b"half")
            raise RuntimeError("stage failed midway")
        payload = {"seed": context.seed, "inputs": {k: v.hash for k, v in context.inputs.items()}}
        (context.artifact_dir / "out.json").write_text(json.dumps(payload))
        return {"metric": 1.5}


class FakeStage1(_Counting):
    name = "shape_stage1"


class FakePrototypes(_Counting):
    name = "prototypes"
    consumes = ("shape_stage1",)
