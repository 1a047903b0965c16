"""Two fake pipeline stages that count their runs, for tests of the pipeline itself.

They stand in for ``shape_stage1`` and ``pose`` and read their typed recipe sections, so the
tests vary real recipe keys (``shape_stage1.seed``, ``pose.epochs``). The data folder, a
failure switch and an interruption switch are module globals the tests set (or, in a
``gce fit`` subprocess, environment variables read by :mod:`helpers.fake_fit`).

The pose stage writes a ``metrics.json`` as the real one does (every AP equals its
``pose.epochs``), so ``gce compare`` reads its artifacts. With ``pose.epochs`` in
``DATA["interrupt"]`` it behaves as a preempted run: it writes ``checkpoints/last.ckpt`` and
raises :class:`~gce.tasks.interrupt.Interrupted` (SIGTERM), unless it is resuming; with
``pose.epochs`` in ``DATA["block"]`` it writes the checkpoint, the file ``blocked`` (holding its
parent's pid) beside the data folder, and then trains until a signal stops it.
"""

from __future__ import annotations

import json
import os
import signal
import time
import zipfile
from pathlib import Path
from typing import Any

from gce.pipeline.runner import LAST_CHECKPOINT, Stage, StageContext
from gce.tasks.interrupt import Interrupted

DATA: dict[str, Any] = {"root": None, "fail": set(), "interrupt": set(), "block": set()}
METRICS = ("IoU50", "10deg5cm")


class _Counting(Stage):
    def config(self) -> Any:
        return getattr(self.loaded.recipe, self.name)

    def data_paths(self) -> list[Path]:
        return [Path(DATA["root"])]

    def run(self, context: StageContext) -> dict[str, Any]:
        log = Path(DATA["root"]).parent / "runs.log"
        resumed = "-resumed" if context.resume_from is not None else ""
        with log.open("a") as handle:
            handle.write(f"{self.name}{resumed}\n")
        epochs = getattr(self.config(), "epochs", None)
        if context.resume_from is None and epochs in {*DATA["interrupt"], *DATA["block"]}:
            checkpoint = context.run_dir / LAST_CHECKPOINT
            checkpoint.parent.mkdir(parents=True, exist_ok=True)
            with zipfile.ZipFile(checkpoint, "w") as archive:  # the layout torch.save writes
                archive.writestr("last/data.pkl", b"epoch 1")
            if epochs in DATA["interrupt"]:
                raise Interrupted(signal.SIGTERM)
            (Path(DATA["root"]).parent / "blocked").write_text(str(os.getppid()))
            time.sleep(120)  # "training" until a signal stops gce fit
        if self.name in DATA["fail"]:
            (context.artifact_dir / "partial.bin").write_bytes(b"half")
            raise RuntimeError("stage failed midway")
        payload = {"seed": context.seed, "inputs": {k: v.hash for k, v in context.inputs.items()}}
        (context.artifact_dir / "out.json").write_text(json.dumps(payload))
        if self.name == "pose":
            value = float(epochs or 0)
            table = {
                "protocol": "housecat6d",
                "iou": "legacy",
                "classes": ["box", "cup"],
                "metrics": {
                    m: {"mean": value, "per_class": {"box": value, "cup": value}} for m in METRICS
                },
            }
            (context.artifact_dir / "metrics.json").write_text(json.dumps(table))
        return {"metric": 1.5}


class FakeStage1(_Counting):
    name = "shape_stage1"


class FakePose(_Counting):
    name = "pose"
    consumes = ("shape_stage1",)
