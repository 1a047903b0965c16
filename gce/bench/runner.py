"""Run the measures of ``gce bench``, each in its own spawned process (or all in this one).

A child per measure (``multiprocessing`` ``spawn``, not a daemon so a 2-worker DataLoader can
start its workers) reports its own peak RSS (``ru_maxrss`` of the child: the import, the
network, the measure) and, for the loader, the peak of its reaped workers; the setup's share
(after building the network, before measuring) is reported beside it. With
``isolate=False`` (``--in-process``) every measure runs here and ``peak_rss_mb`` is the
process's high-water mark so far, a ceiling for the measure, not its own.
"""

from __future__ import annotations

import dataclasses
import datetime
import multiprocessing
import statistics
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

from gce.bench import machine

INFERENCE_BATCHES = (1, 8)
TRAIN_BATCHES = (8, 36)
STAGE2_BATCHES = (1, 8)
LOADER_WORKERS = (0, 2)
MEASURES = (
    "inference",
    "train_step",
    "memory",
    "stage2",
    "datamodule",
    "evaluate",
    "context",
    "bf16",
    "compile",
)
MEMORY_RUNS = 3
"""Isolated batch-36 training steps of the ``memory`` measure (median and spread reported)."""
"""Measure groups ``--measures`` selects from (``profile`` runs with ``--profile``)."""


@dataclasses.dataclass
class BenchOptions:
    """What ``gce bench`` measures and how.

    Attributes:
        config: ``paper``, ``demo`` or a recipe file.
        device: ``cpu`` or ``cuda``.
        repeat: Timed runs per measure (after one warm-up); the median is reported.
        quick: Smoke-test sizes: one timed run, small GEMMs, few loader batches, a tiny
            generated dataset, 100 evaluate images (the targets are then not judged).
        isolate: One spawned process per measure (honest peak RSS); ``False`` runs all here.
        data_root: Dataset (HouseCat6D layout) for the loader measure; ``None`` generates a
            SynthCat at the recipe's frame size into a temporary folder.
        images: Result images of the evaluate measure.
        measures: Subset of :data:`MEASURES`.
        profile: Also profile a batch-8 training step (torch.profiler) and the loader
            (cProfile).
        threads: torch intra-op threads (0: torch's default).
        clock: ``wall`` or ``cpu``: the clock rates and targets read (both are recorded; see
            :mod:`gce.bench.timing`). The matmul limit is measured on the same clock.
        loader_batches: Timed loader batches per worker setting.
        loader_batch_size: Loader batch size (samples/s hardly depends on it).
        overrides: ``key=value`` recipe overrides, as ``gce fit`` takes them (e.g.
            ``pose.network.activation_checkpointing=false`` for a before/after pair).
    """

    config: str = "paper"
    device: str = "cpu"
    repeat: int = 2
    quick: bool = False
    isolate: bool = True
    data_root: str | None = None
    images: int = 2750
    measures: tuple[str, ...] = MEASURES
    profile: bool = False
    threads: int = 0
    clock: str = "wall"
    loader_batches: int = 6
    loader_batch_size: int = 8
    overrides: tuple[str, ...] = ()


_MODEL_CACHE: dict[tuple[str, str, tuple[str, ...]], Any] = {}


def _model(options: BenchOptions) -> Any:
    from gce.bench.model import build_bench_model

    key = (options.config, options.device, options.overrides)
    if key not in _MODEL_CACHE:
        _MODEL_CACHE.clear()
        _MODEL_CACHE[key] = build_bench_model(
            options.config, options.device, overrides=options.overrides
        )
    return _MODEL_CACHE[key]


def run_task(task: str, params: dict[str, Any], options: BenchOptions) -> dict[str, Any]:
    """Run one measure in this process; returns its result with RSS figures added."""
    import torch

    if options.threads:
        torch.set_num_threads(options.threads)
    limit = float(params.get("limit_gflops", 1.0))
    needs_model = task in (
        "model",
        "inference",
        "train_step",
        "stage2",
        "profile",
        "context",
        "bf16",
        "compile",
    )
    model: Any = _model(options) if needs_model else None
    setup_rss = machine.peak_rss_mb()
    start = time.perf_counter()
    if task == "model":
        from gce.bench.flops import count_flops
        from gce.bench.inference import cached_image_tokens
        from gce.bench.reformulations import projection_flops

        network = model.network.eval()
        batch = model.batch(1)
        full = count_flops(lambda: network.forward_batch(batch), network)
        with torch.no_grad():
            tokens = network.image_tokens(batch[network.image_encoder.input_key])
        with cached_image_tokens(network, tokens):
            bare = count_flops(lambda: network.forward_batch(batch), network)
        result = {
            "trainable_parameters": model.trainable_parameters(),
            "total_parameters": sum(p.numel() for p in network.parameters()),
            "parameters_by_module": model.parameters_by_module(),
            "image_encoder": type(network.image_encoder).__name__,
            "image_encoder_pretrained": bool(getattr(network.image_encoder, "pretrained", False)),
            "gflop_per_object": full["total"] / 1e9,
            "gflop_per_object_without_image_encoder": bare["total"] / 1e9,
            "gflop_by_module": {k: v / 1e9 for k, v in full["by_module"].items()},
            "gflop_by_op": {k: v / 1e9 for k, v in full["by_op"].items()},
            "image_projection_gflop": projection_flops(network, batch),
        }
    elif task == "inference":
        from gce.bench.inference import measure_inference

        result = measure_inference(
            model, params["batch"], params["with_encoder"], options.repeat, limit, options.clock
        )
    elif task == "train_step":
        from gce.bench.train_step import measure_train_step

        result = measure_train_step(model, params["batch"], options.repeat, limit, options.clock)
    elif task == "stage2":
        from gce.bench.stage2 import measure_stage2

        result = measure_stage2(model, params["batch"], options.repeat, limit, options.clock)
    elif task == "profile":
        from gce.bench.profile import profile_train_step

        result = profile_train_step(model, params["batch"])
    elif task == "datamodule":
        from gce.bench.datamodule import measure_datamodule
        from gce.bench.model import load_bench_recipe

        result = measure_datamodule(
            load_bench_recipe(options.config, options.overrides),
            params["root"],
            params["workers"],
            params["batches"],
            params["batch_size"],
            profile=options.profile,
            clock=options.clock,
        )
    elif task == "context":
        from gce.bench.model import build_bench_model
        from gce.bench.variants import baseline_overrides, measure_context_cost

        config, extra = baseline_overrides(
            options.config, model.loaded.recipe.pose.network.feature_dim
        )
        baseline = build_bench_model(config, options.device, overrides=options.overrides + extra)
        result = measure_context_cost(
            model, baseline, params["batch"], options.repeat, options.clock, params["with_encoder"]
        )
        result["baseline"] = {"recipe": config, "overrides": list(extra)}
    elif task == "bf16":
        from gce.bench.variants import measure_bf16

        result = measure_bf16(model, params["batch"], options.repeat, options.clock)
    elif task == "compile":
        from gce.bench.variants import measure_compile

        result = measure_compile(
            model,
            params["batch"],
            options.repeat,
            options.clock,
            params.get("backend", "inductor"),
        )
    elif task == "evaluate":
        from gce.bench.evaluate import measure_evaluate

        result = measure_evaluate(params["images"], clock=options.clock)
    else:
        raise ValueError(f"unknown bench task {task!r}")
    result["measure_s"] = time.perf_counter() - start
    result["setup_peak_rss_mb"] = setup_rss
    result["peak_rss_mb"] = machine.peak_rss_mb()
    children = machine.peak_rss_mb(children=True)
    if children:
        result["peak_rss_children_mb"] = children
    return result


def _child(conn: Any, task: str, params: dict[str, Any], options: BenchOptions) -> None:
    try:
        conn.send(run_task(task, params, options))
    except BaseException as error:  # reported by the parent; the child exits either way
        message = f"{type(error).__name__}: {error}"
        conn.send({"error": message, "traceback": traceback.format_exc()})
    finally:
        conn.close()


def run_isolated(task: str, params: dict[str, Any], options: BenchOptions) -> dict[str, Any]:
    """Run one measure in a fresh spawned process and return its result."""
    context = multiprocessing.get_context("spawn")
    receiver, sender = context.Pipe(duplex=False)
    process = context.Process(target=_child, args=(sender, task, params, options))
    start = time.perf_counter()
    process.start()
    sender.close()
    try:
        result = receiver.recv()
    except EOFError:
        result = {"error": "the measuring process died without a result (out of memory?)"}
    process.join()
    result["process_s"] = time.perf_counter() - start
    if process.exitcode not in (0, None) and "error" not in result:
        result["error"] = f"the measuring process exited with code {process.exitcode}"
    return result


def summarise_memory(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Median and spread of the isolated batch-36 steps' peak RSS (failed runs left out)."""
    peaks = sorted(r["peak_rss_mb"] for r in runs if "error" not in r and "peak_rss_mb" in r)
    if not peaks:
        return {"runs": 0}
    return {
        "runs": len(peaks),
        "peak_rss_mb": peaks,
        "median_peak_rss_mb": statistics.median(peaks),
        "spread_mb": peaks[-1] - peaks[0],
    }


def plan(options: BenchOptions, limit: float, root: str | None) -> list[tuple[str, str, dict]]:
    """The ``(section, task, params)`` list of a run, in order."""
    tasks: list[tuple[str, str, dict]] = [("model", "model", {})]
    base: dict[str, Any] = {"limit_gflops": limit}
    if "inference" in options.measures:
        for with_encoder in (True, False):
            for batch in INFERENCE_BATCHES:
                params = {**base, "batch": batch, "with_encoder": with_encoder}
                tasks.append(("inference", "inference", params))
    if "train_step" in options.measures:
        tasks += [("train_step", "train_step", {**base, "batch": b}) for b in TRAIN_BATCHES]
    if "memory" in options.measures:
        runs = 1 if options.quick else MEMORY_RUNS
        tasks += [
            ("memory", "train_step", {**base, "batch": TRAIN_BATCHES[-1], "run": i})
            for i in range(runs)
        ]
    if options.profile:
        tasks.append(("profile", "profile", {"batch": TRAIN_BATCHES[0]}))
    if "stage2" in options.measures:
        tasks += [("stage2", "stage2", {**base, "batch": b}) for b in STAGE2_BATCHES]
    if "datamodule" in options.measures and root is not None:
        batches = 2 if options.quick else options.loader_batches
        for workers in LOADER_WORKERS:
            params = {
                "root": root,
                "workers": workers,
                "batches": batches,
                "batch_size": 2 if options.quick else options.loader_batch_size,
            }
            tasks.append(("datamodule", "datamodule", params))
    if "evaluate" in options.measures:
        tasks.append(("evaluate", "evaluate", {"images": options.images}))
    variant_batch = 2 if options.quick else INFERENCE_BATCHES[-1]
    if "context" in options.measures:
        for with_encoder in (True, False):
            params = {"batch": variant_batch, "with_encoder": with_encoder}
            tasks.append(("context", "context", params))
    for measure in ("bf16", "compile"):
        if measure in options.measures:
            tasks.append((measure, measure, {"batch": variant_batch}))
    return tasks


def _dataset(options: BenchOptions, folder: Path) -> dict[str, Any]:
    from gce.bench.datamodule import frame_size, generate_dataset
    from gce.bench.model import load_bench_recipe

    if options.data_root is not None:
        return {"root": str(options.data_root), "generated": False}
    size = frame_size(load_bench_recipe(options.config, options.overrides))
    if options.quick:
        info = generate_dataset(folder / "synthcat", (160, 120), scenes=1, frames_per_scene=4)
    else:
        info = generate_dataset(folder / "synthcat", size, scenes=2, frames_per_scene=8)
    return {**info, "generated": True}


def run_bench(options: BenchOptions, log: Any = print, checkpoint: Any = None) -> dict[str, Any]:
    """Measure everything ``options`` asks for; returns the report (see :mod:`gce.bench`).

    Args:
        options: What to measure.
        log: Progress messages (one line per measure).
        checkpoint: Called with the report so far (``"complete": False``) after each measure,
            e.g. to keep a partial JSON of a long run; the returned report has
            ``"complete": True``.
    """
    import torch

    from gce.bench.model import load_bench_recipe, recipe_path
    from gce.bench.targets import check_targets

    started = time.perf_counter()
    if options.threads:
        torch.set_num_threads(options.threads)
    if options.quick:
        options = dataclasses.replace(options, repeat=1, images=min(options.images, 100))
    loaded = load_bench_recipe(options.config, options.overrides)  # fail early on a bad recipe
    report: dict[str, Any] = {
        "benchmark": "gce bench",
        "config": options.config,
        "recipe": str(recipe_path(options.config)),
        "options": {k: v for k, v in dataclasses.asdict(options).items()},
        "machine": machine.machine_info(options.device),
        "rss_method": (
            "ru_maxrss of a spawned process per measure (import + network + measure); "
            "setup_peak_rss_mb is the part before the measure"
            if options.isolate
            else "ru_maxrss high-water mark of the one process running every measure "
            "(an upper bound per measure)"
        ),
        "sizes": {
            "num_points": loaded.recipe.data.config.num_points,
            "image_size": loaded.recipe.data.config.image_size,
            "num_keypoints": loaded.recipe.pose.network.num_keypoints,
            "feature_dim": loaded.recipe.pose.network.feature_dim,
        },
    }
    log("measuring the matmul limit")
    report["matmul"] = machine.matmul_limit(
        options.device,
        repeat=2 if options.quick else 5,
        scale=0.25 if options.quick else 1.0,
        clock=options.clock,
    )
    limit = report["matmul"]["practical_gflops"]
    with tempfile.TemporaryDirectory(prefix="gce-bench-") as folder:
        dataset = None
        if "datamodule" in options.measures:
            log("preparing the loader's dataset")
            dataset = _dataset(options, Path(folder))
        tasks = plan(options, limit, dataset["root"] if dataset else None)
        for section, task, params in tasks:
            shown = {k: v for k, v in params.items() if k not in ("limit_gflops", "root")}
            log(f"{task} {shown}")
            # peak memory is only honest in a process of its own: the memory runs always spawn
            runner = run_isolated if options.isolate or section == "memory" else run_task
            result = runner(task, params, options)
            if "error" in result:
                log(f"  failed: {result['error']}")
            if section == "model":
                report["model"] = result
            elif section in ("profile", "evaluate"):
                report[section] = result
            else:
                report.setdefault(section, []).append(result)
            if checkpoint is not None:
                checkpoint({**report, "complete": False})
        if dataset is not None:
            report["datamodule_dataset"] = dataset
    report["machine"]["load_average_at_end"] = machine.load_average()
    report["machine"]["finished_at"] = datetime.datetime.now().isoformat(timespec="seconds")
    report["wall_s"] = time.perf_counter() - started
    if report.get("memory"):
        report["memory_summary"] = summarise_memory(report["memory"])
    report["targets"] = check_targets(report)
    report["complete"] = True
    return report
