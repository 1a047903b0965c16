"""Write a SynthCat dataset in the HouseCat6D layout.

See docs/reference-behaviour.md#housecat6d-layout and docs/synthcat.md.

Layout under the output root::

    scene01/ ... sceneNN/          training scenes, training instances only
    val_scene1/ ...                validation scenes: new scenes and views of *training*
                                   instances (never a held-out instance)
    test_scene1/ ...               test scenes, held-out instances only
    obj_models_small_size_final/<cat>/<cat>-<name>.obj (+ <cat>-<name>.parts.npy)
    synthcat.json                  manifest: generator parameters (difficulty included),
                                   instance splits, completion

and inside each scene ``rgb/``, ``depth/`` (uint16 mm), ``instance/`` (id in the red channel),
``labels/XXXXXX_label.pkl``, ``intrinsics.txt``, ``meta.txt`` (no final newline),
``obj_pose_final/<model>.txt`` (object→table pose, 4×4) and the extra ``parts/XXXXXX.png``
(global part ids, uint8), which readers of the real layout ignore. Labels carry the extra key
``visib_fract`` (each instance's visible fraction, :mod:`gce.config.components.difficulty`).

Determinism: every random draw comes from a generator seeded by (seed, split, scene, frame),
so the bytes written do not depend on the number of workers or on the order frames finish.
"""

from __future__ import annotations

import json
import multiprocessing
import pickle
import shutil
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from gce.config.components.difficulty import (
    Difficulty,
    DifficultyConfig,
    resolve_difficulty,
)
from gce.data.synthcat.scenes import (
    Frame,
    SceneLayout,
    build_caster,
    default_intrinsics,
    render_frame,
    sample_layout,
    silhouette_casters,
)
from gce.data.synthcat.shapes import (
    CATEGORIES,
    SynthShape,
    build_instance,
    class_id,
    export_model,
    model_name,
)
from gce.errors import UserError

MANIFEST = "synthcat.json"
MODELS_DIR = "obj_models_small_size_final"
FORMAT_VERSION = 1
_SPLIT_CODES = {"train": 1, "val": 2, "test": 3}


@dataclass(frozen=True)
class SynthConfig:
    """Everything that determines a SynthCat dataset's content.

    Attributes:
        scenes: Number of training scenes (``scene01`` ...).
        frames_per_scene: Frames rendered per scene (all splits).
        instances_per_category: Training instances per category.
        heldout_per_category: Held-out (test) instances per category.
        seed: Dataset seed.
        size: Image (width, height).
        val_scenes: Number of ``val_scene*``: new scenes and views of the training instances,
            or of the validation-only instances when ``val_heldout_per_category > 0``.
        val_heldout_per_category: Instances per category that appear only in ``val_scene*``
            (never trained on, never in the test scenes), so validation measures unseen
            instances without touching the test split. 0: val scenes show training instances.
        test_scenes: Number of ``test_scene*`` (held-out instances).
        categories: Categories to generate, in HouseCat6D order; ids stay HouseCat6D's.
        objects_per_scene: (min, max) objects per scene (capped by the instances available).
        depth_noise: Sensor-like depth noise and holes.
        val_heldout_per_category: See above.
        difficulty: Occluders, truncation, transparent depth and noise level
            (:class:`~gce.config.components.difficulty.Difficulty`; default the ``clean`` preset).
    """

    scenes: int = 2
    frames_per_scene: int = 4
    instances_per_category: int = 3
    heldout_per_category: int = 1
    seed: int = 0
    size: tuple[int, int] = (640, 480)
    val_scenes: int = 1
    test_scenes: int = 1
    categories: tuple[str, ...] = CATEGORIES
    objects_per_scene: tuple[int, int] = (4, 7)
    depth_noise: bool = True
    val_heldout_per_category: int = 0
    difficulty: Difficulty = field(default_factory=Difficulty)

    def validate(self) -> None:
        """Raise :class:`UserError` naming the first invalid parameter."""
        self.difficulty.validate(CATEGORIES)
        unknown = [c for c in self.categories if c not in CATEGORIES]
        if unknown or not self.categories:
            raise UserError(
                f"SynthCat categories {list(self.categories)}: unknown {unknown or 'none given'}; "
                f"choose from {list(CATEGORIES)}."
            )
        checks = [
            ("scenes", self.scenes, 0),
            ("frames_per_scene", self.frames_per_scene, 1),
            ("instances_per_category", self.instances_per_category, 1),
            ("heldout_per_category", self.heldout_per_category, 0),
            ("val_scenes", self.val_scenes, 0),
            ("val_heldout_per_category", self.val_heldout_per_category, 0),
            ("test_scenes", self.test_scenes, 0),
        ]
        for name, value, low in checks:
            if int(value) < low:
                raise UserError(f"SynthCat: {name} = {value}, must be >= {low}.")
        if self.test_scenes > 0 and self.heldout_per_category == 0:
            raise UserError(
                "SynthCat: test scenes use held-out instances only, but heldout_per_category = 0. "
                "Pass --heldout-per-category >= 1 or --test-scenes 0."
            )
        w, h = self.size
        if w < 32 or h < 32:
            raise UserError(f"SynthCat: image size {w}x{h} is too small; use at least 32x32.")
        lo, hi = self.objects_per_scene
        if lo < 1 or hi < lo:
            raise UserError(
                f"SynthCat: objects_per_scene = {self.objects_per_scene} is not a range."
            )


@dataclass(frozen=True)
class ScenePlan:
    """One scene to write: its split, folder name, seeds and instance names (in id order)."""

    split: str
    name: str
    index: int
    models: tuple[str, ...]


@dataclass
class GenerationSummary:
    """What :func:`generate` did.

    Attributes:
        root: Dataset root.
        frames: Frames per split.
        train_instances: Model names of the training instances (used by train and val).
        heldout_instances: Model names of the held-out instances (test only).
        seconds: Wall time of the rendering.
        skipped: True when an identical complete dataset was already there.
    """

    root: Path
    frames: dict[str, int] = field(default_factory=dict)
    train_instances: list[str] = field(default_factory=list)
    heldout_instances: list[str] = field(default_factory=list)
    seconds: float = 0.0
    skipped: bool = False


def instance_split(config: SynthConfig) -> tuple[list[str], list[str]]:
    """Model names of the training and held-out instances."""
    k, h = config.instances_per_category, config.heldout_per_category
    train = [model_name(c, i) for c in config.categories for i in range(k)]
    heldout = [model_name(c, i) for c in config.categories for i in range(k, k + h)]
    return train, heldout


def val_instances(config: SynthConfig) -> list[str]:
    """Model names shown in the val scenes: the validation-only pool, else the training one."""
    start = config.instances_per_category + config.heldout_per_category
    pool = [
        model_name(c, i)
        for c in config.categories
        for i in range(start, start + config.val_heldout_per_category)
    ]
    return pool or instance_split(config)[0]


def build_shapes(config: SynthConfig) -> dict[str, SynthShape]:
    """All instances (training, held-out and validation-only) by model name."""
    n = (
        config.instances_per_category
        + config.heldout_per_category
        + config.val_heldout_per_category
    )
    shapes = {}
    for category in config.categories:
        for i in range(n):
            shape = build_instance(category, i, config.seed)
            shapes[shape.name] = shape
    return shapes


def _rng(config: SynthConfig, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([config.seed, *keys]))


def plan_scenes(config: SynthConfig) -> list[ScenePlan]:
    """Scene folders and their instances; pools are cycled so every instance gets used."""
    train, heldout = instance_split(config)
    plans = []
    splits = [
        ("train", config.scenes, train, lambda i: f"scene{i + 1:02d}"),
        ("val", config.val_scenes, val_instances(config), lambda i: f"val_scene{i + 1}"),
        ("test", config.test_scenes, heldout, lambda i: f"test_scene{i + 1}"),
    ]
    for split, count, pool, namer in splits:
        if count == 0:
            continue
        code = _SPLIT_CODES[split]
        rng = _rng(config, code, 0xA551)
        stream: list[str] = []
        for i in range(count):
            lo, hi = config.objects_per_scene
            n = min(int(rng.integers(lo, hi + 1)), len(pool))
            chosen: list[str] = []
            while len(chosen) < n:
                if not stream:
                    stream = [pool[j] for j in rng.permutation(len(pool))]
                candidate = next((m for m in stream if m not in chosen), None)
                if candidate is None:  # the rest of the stream is already in this scene
                    stream = []
                    continue
                stream.remove(candidate)
                chosen.append(candidate)
            plans.append(ScenePlan(split, namer(i), i, tuple(chosen)))
    return plans


def scene_layout(
    config: SynthConfig, plan: ScenePlan, shapes: dict[str, SynthShape]
) -> SceneLayout:
    """The deterministic layout of one planned scene."""
    rng = _rng(config, _SPLIT_CODES[plan.split], plan.index, 1)
    return sample_layout([shapes[m] for m in plan.models], rng)


def frame_rng(config: SynthConfig, plan: ScenePlan, frame: int) -> np.random.Generator:
    """The generator of one frame (camera, image noise, depth noise)."""
    return _rng(config, _SPLIT_CODES[plan.split], plan.index, frame, 2)


def _write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise UserError(f"could not write {path}; check that the folder is writable.")


def write_frame(scene_dir: Path, index: int, frame: Frame) -> None:
    """Write one frame's rgb / depth / instance / parts PNGs and its label pickle."""
    stem = f"{index:06d}"
    _write_png(scene_dir / "rgb" / f"{stem}.png", frame.rgb[:, :, ::-1])
    _write_png(scene_dir / "depth" / f"{stem}.png", frame.depth_mm)
    instance = np.zeros((*frame.instance.shape, 3), np.uint8)
    instance[:, :, 2] = frame.instance  # OpenCV channel 2 = red holds the id
    _write_png(scene_dir / "instance" / f"{stem}.png", instance)
    _write_png(scene_dir / "parts" / f"{stem}.png", frame.parts)
    with open(scene_dir / "labels" / f"{stem}_label.pkl", "wb") as fh:
        pickle.dump(frame.label, fh, protocol=4)


def write_scene_files(scene_dir: Path, layout: SceneLayout, K: np.ndarray) -> None:
    """Write ``intrinsics.txt``, ``meta.txt`` and ``obj_pose_final/`` and the frame folders."""
    for sub in ("rgb", "depth", "instance", "labels", "parts", "obj_pose_final"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    np.savetxt(scene_dir / "intrinsics.txt", K, fmt="%.6f")
    lines = [f"{o.instance_id} {class_id(o.shape.category)} {o.shape.name}" for o in layout.objects]
    # no final newline: the reference readers count objects as newlines + 1
    (scene_dir / "meta.txt").write_text("\n".join(lines))
    for o in layout.objects:
        np.savetxt(scene_dir / "obj_pose_final" / f"{o.shape.name}.txt", o.obj_to_world, fmt="%.8f")


# ----------------------------------------------------------------------------- workers

_STATE: dict = {}


def _init_worker(config: SynthConfig, root: str) -> None:
    _STATE.clear()
    _STATE.update(
        config=config,
        root=Path(root),
        shapes=build_shapes(config),
        plans={p.name: p for p in plan_scenes(config)},
        scene=None,
    )


def _render_task(task: tuple[str, int]) -> tuple[str, int]:
    scene_name, frame = task
    config: SynthConfig = _STATE["config"]
    plan: ScenePlan = _STATE["plans"][scene_name]
    if _STATE["scene"] is None or _STATE["scene"][0] != scene_name:
        layout = scene_layout(config, plan, _STATE["shapes"])
        _STATE["scene"] = (scene_name, layout, build_caster(layout), silhouette_casters(layout))
    _, layout, caster, silhouettes = _STATE["scene"]
    K = default_intrinsics(*config.size)
    result = render_frame(
        layout,
        caster,
        K,
        config.size,
        frame_rng(config, plan, frame),
        config.depth_noise,
        config.difficulty,
        silhouettes,
    )
    write_frame(_STATE["root"] / scene_name, frame, result)
    return task


def _run_tasks(
    config: SynthConfig, root: Path, tasks: list[tuple[str, int]], workers: int
) -> Iterator[tuple[str, int]]:
    if workers <= 0:
        _init_worker(config, str(root))
        for task in tasks:
            yield _render_task(task)
        _STATE.clear()
        return
    # spawn: no forked copies of a parent's thread pools (torch / OpenMP / embree)
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(workers, initializer=_init_worker, initargs=(config, str(root))) as pool:
        yield from pool.imap_unordered(_render_task, tasks, chunksize=1)


# ----------------------------------------------------------------------------- overwrite policy


def _manifest(config: SynthConfig, complete: bool) -> dict:
    train, heldout = instance_split(config)
    return {
        "format": "synthcat",
        "version": FORMAT_VERSION,
        "layout": "housecat6d",
        "config": asdict(config),
        "train_instances": train,
        "heldout_instances": heldout,
        "val_instances": val_instances(config),
        "complete": complete,
    }


def _owned_entries(root: Path) -> list[Path]:
    return sorted(
        p
        for p in root.iterdir()
        if p.name == MANIFEST
        or p.name == MODELS_DIR
        or (p.is_dir() and p.name.startswith(("scene", "val_scene", "test_scene")))
    )


def _prepare_root(root: Path, config: SynthConfig, force: bool) -> bool:
    """Check the output folder; returns True when an identical complete dataset is there."""
    if root.exists() and not root.is_dir():
        raise UserError(f"SynthCat output {root} exists and is not a folder; choose another --out.")
    if not root.exists() or not any(root.iterdir()):
        root.mkdir(parents=True, exist_ok=True)
        return False
    manifest_path = root / MANIFEST
    old = None
    if manifest_path.is_file():
        try:
            old = json.loads(manifest_path.read_text())
        except (OSError, json.JSONDecodeError):
            old = None
    wanted = json.loads(json.dumps(_manifest(config, True)))
    same = (
        old is not None
        and old.get("config") == wanted["config"]
        and old.get("version") == FORMAT_VERSION
    )
    if same and old is not None and old.get("complete"):
        return True
    if same:  # an interrupted run with the same parameters: regenerate it deterministically
        return False
    if not force:
        what = (
            "a different SynthCat dataset"
            if old is not None
            else "files that are not a SynthCat dataset"
        )
        raise UserError(
            f"SynthCat output {root} is not empty: it holds {what}. Nothing was written. "
            "Choose an empty or new --out, or pass --force to delete its scene*/, val_scene*/, "
            f"test_scene*/, {MODELS_DIR}/ and {MANIFEST} first."
        )
    for entry in _owned_entries(root):
        if entry.is_dir():
            shutil.rmtree(entry)
        else:
            entry.unlink()
    return False


# ----------------------------------------------------------------------------- entry point


def generate(
    out_dir: str | Path,
    *,
    scenes: int = 2,
    frames_per_scene: int = 4,
    instances_per_category: int = 3,
    heldout_per_category: int = 1,
    seed: int = 0,
    size: tuple[int, int] = (640, 480),
    workers: int = 0,
    categories: list[str] | tuple[str, ...] | None = None,
    val_scenes: int = 1,
    val_heldout_per_category: int = 0,
    test_scenes: int = 1,
    objects_per_scene: tuple[int, int] = (4, 7),
    depth_noise: bool = True,
    difficulty: str | Difficulty | DifficultyConfig | dict | None = None,
    force: bool = False,
    progress: bool = False,
) -> GenerationSummary:
    """Generate a SynthCat dataset in the HouseCat6D layout.

    The same arguments (except ``workers``, ``force`` and ``progress``) always give
    byte-identical files. An existing identical, complete dataset is left alone.

    Args:
        out_dir: Dataset root (created). Its path should not contain ``rgb``: HouseCat6D
            readers derive the other paths by replacing ``rgb`` in the rgb path.
        scenes: Training scenes.
        frames_per_scene: Frames per scene.
        instances_per_category: Training instances per category.
        heldout_per_category: Held-out instances per category (test scenes only).
        seed: Dataset seed.
        size: Image (width, height).
        workers: Worker processes (0 = render in this process).
        categories: Subset of the HouseCat6D categories (default all ten).
        val_scenes: Validation scenes (new scenes and views).
        val_heldout_per_category: Validation-only instances per category (0: the val scenes
            show training instances).
        test_scenes: Test scenes (held-out instances).
        objects_per_scene: (min, max) objects per scene.
        depth_noise: Sensor-like depth noise and holes.
        difficulty: A preset name (``clean``, ``moderate``, ``hard``), a
            :class:`~gce.config.components.difficulty.DifficultyConfig` (preset + overrides), its
            dict form or a resolved :class:`~gce.config.components.difficulty.Difficulty`;
            default ``clean``.
        force: Replace a different dataset found in ``out_dir``.
        progress: Show a rich progress bar.

    Returns:
        A :class:`GenerationSummary`.

    Raises:
        UserError: Invalid parameters, or ``out_dir`` holds other data and ``force`` is False.
    """
    if isinstance(categories, str):
        categories = [categories]
    chosen = tuple(c for c in CATEGORIES if categories is None or c in categories)
    if categories is not None and len(chosen) != len(set(categories)):
        chosen = tuple(categories)  # let validate() name the unknown ones
    config = SynthConfig(
        scenes=int(scenes),
        frames_per_scene=int(frames_per_scene),
        instances_per_category=int(instances_per_category),
        heldout_per_category=int(heldout_per_category),
        seed=int(seed),
        size=(int(size[0]), int(size[1])),
        val_scenes=int(val_scenes),
        test_scenes=int(test_scenes),
        categories=chosen,
        objects_per_scene=(int(objects_per_scene[0]), int(objects_per_scene[1])),
        depth_noise=bool(depth_noise),
        val_heldout_per_category=int(val_heldout_per_category),
        difficulty=resolve_difficulty(difficulty),
    )
    config.validate()
    root = Path(out_dir)
    train, heldout = instance_split(config)
    plans = plan_scenes(config)
    frames = {s: sum(config.frames_per_scene for p in plans if p.split == s) for s in _SPLIT_CODES}
    summary = GenerationSummary(root, frames, train, heldout)
    if _prepare_root(root, config, force):
        summary.skipped = True
        return summary

    (root / MANIFEST).write_text(json.dumps(_manifest(config, False), indent=2))
    shapes = build_shapes(config)
    models_root = root / MODELS_DIR
    for shape in shapes.values():
        export_model(shape, models_root)
    K = default_intrinsics(*config.size)
    tasks = []
    for plan in plans:
        write_scene_files(root / plan.name, scene_layout(config, plan, shapes), K)
        tasks += [(plan.name, f) for f in range(config.frames_per_scene)]

    start = time.perf_counter()
    if progress:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

        columns = (
            "[progress.description]{task.description}",
            BarColumn(),
            MofNCompleteColumn(),
            TimeRemainingColumn(),
        )
        with Progress(*columns) as bar:
            job = bar.add_task("SynthCat frames", total=len(tasks))
            for _ in _run_tasks(config, root, tasks, workers):
                bar.advance(job)
    else:
        for _ in _run_tasks(config, root, tasks, workers):
            pass
    summary.seconds = time.perf_counter() - start
    (root / MANIFEST).write_text(json.dumps(_manifest(config, True), indent=2))
    return summary
