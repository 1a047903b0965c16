"""``gce test`` and ``gce validate RECIPE|MODEL [key=value ...] [--out DIR]``: evaluate a pose.

With a recipe, finds its pose artifact in the store (train it with ``gce fit`` first), rebuilds
the network from the recipe and loads its weights. With a model file (``gce export`` or
``gce import-agpose``), rebuilds the network from the file and reads the dataset of the file's
recipe, the overrides applied (``data.root=/path/to/housecat6d``). Then it runs the test split
(writing standard result pickles and the metric tables) or the validation split, on one device.
"""

from __future__ import annotations

import argparse
import datetime as dt
from pathlib import Path
from typing import cast

from gce.commands.outputs import output_folder
from gce.config.recipe import load_recipe, load_recipe_text
from gce.console import console as make_console
from gce.errors import UserError
from gce.pipeline.runner import Pipeline
from gce.pipeline.stages.pose import PoseStage


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument(
        "recipe",
        help="the recipe the pose stage was trained with, or a model file written by "
        "`gce export` / `gce import-agpose` (then e.g. data.root=DIR says where the dataset is)",
    )
    parser.add_argument("overrides", nargs="*", help="dotted key=value overrides")
    parser.add_argument("--out", help="output folder (default: runs/<recipe>/test/<time>)")
    parser.add_argument(
        "--force",
        action="store_true",
        help="write into a non-empty --out folder another verb or you filled",
    )
    parser.add_argument(
        "--dinov2-weights", help="with a model file: the local DINOv2 weights file it references"
    )


def _is_model_file(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() not in (".yaml", ".yml")


def _load_model_file(args: argparse.Namespace):
    from gce.delivery.predict import load_model

    path = Path(args.recipe)
    model = load_model(path, dinov2_weights=getattr(args, "dinov2_weights", None))
    loaded = load_recipe_text(model.info["recipe"], path, args.overrides)
    if loaded.recipe.data is None:
        raise UserError(f"{path}: the model's recipe has no data section to test on.")
    stage = PoseStage(loaded)
    datamodule = loaded.recipe.data.build(loaded.registry)
    categories = list(datamodule.reader.categories)
    if categories != model.categories:
        raise UserError(
            f"{path}: the model predicts the classes {model.categories}, the dataset "
            f"{loaded.recipe.data.config.root} has {categories}; test it on a dataset of its "
            "own classes (data.name=..., data.root=...)."
        )
    return loaded, stage, datamodule, model.network


def _load(args: argparse.Namespace):
    import torch

    if _is_model_file(Path(args.recipe)):
        return _load_model_file(args)
    loaded = load_recipe(args.recipe, args.overrides)
    pipeline = Pipeline(loaded)
    stage = cast(PoseStage, pipeline.stage("pose"))
    artifact = pipeline.artifact("pose")
    if artifact is None:
        raise UserError(
            f"no trained pose stage for {args.recipe} with these overrides (artifact "
            f"{pipeline.artifact_hash('pose')} is not in {pipeline.store.root}). Run "
            f"`gce fit {args.recipe} {' '.join(args.overrides)}` first."
        )
    datamodule, network = stage.build(pipeline.inputs("pose"))
    state = torch.load(artifact.path / "network.pt", map_location="cpu", weights_only=True)
    network.load_state_dict(state)
    return loaded, stage, datamodule, network


def _out_dir(loaded, args: argparse.Namespace, verb: str) -> Path:
    if args.out:
        return Path(args.out)
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    return Path(loaded.recipe.paths.runs) / loaded.recipe.name / verb / stamp


def run(args: argparse.Namespace) -> int:
    """Test the trained pose network; write results and tables."""
    loaded, stage, datamodule, network = _load(args)
    with output_folder(_out_dir(loaded, args, "test"), "test", args.force) as out:
        loaded.save(out)
        stage.test(stage.task(network), datamodule, out, out / "logs")
    make_console(stderr=True).print(f"results and tables in {out}")
    return 0


def run_validate(args: argparse.Namespace) -> int:
    """Run the validation split and print its protocol metrics."""
    from gce.tasks.trainer import build_trainer

    loaded, stage, datamodule, network = _load(args)
    with output_folder(_out_dir(loaded, args, "validate"), "validate", args.force) as out:
        loaded.save(out)
        trainer = build_trainer(
            loaded,
            "pose",
            out,
            "validate",
            1,
            devices=1,
            strategy="auto",
            num_nodes=1,
            checkpoints=False,
        )
        metrics = trainer.validate(stage.task(network), datamodule=datamodule, verbose=False)
    console = make_console()
    for name, value in sorted((metrics[0] if metrics else {}).items()):
        console.print(f"{name:<20} {value:8.2f}")
    return 0
