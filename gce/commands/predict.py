"""``gce predict``: poses and overlays for your own RGB-D frames.

``gce predict --model model.pt --rgb a.png --depth a.png --intrinsics K.txt (--mask m.png
--category cup | --instances inst.png --labels 1:cup,2:bottle) [--depth-scale 1000] --out DIR``.

One frame (files) or a folder of frames (``--rgb DIR --depth DIR --mask|--instances DIR``,
matched by file stem; one ``--intrinsics`` file for all). Writes ``poses.json`` and
``overlay.png`` into ``--out`` (a folder per frame stem in folder mode).

Input conventions: depth is a 16-bit PNG in units of ``1/--depth-scale`` metres (millimetres by
default; NOCS' 3-channel encoding is read too) or a ``.npy`` of float metres; a binary mask is
any non-zero pixel; an instance PNG holds the id in its only channel, or in the red channel of
a colour PNG (the HouseCat6D / SynthCat convention). The intrinsics file holds a 3×3 matrix or
the four numbers ``fx fy cx cy``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gce.devices import resolve_device
from gce.errors import UserError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".npy", ".tif", ".tiff")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument("--model", required=True, help="model file written by `gce export`")
    parser.add_argument("--rgb", required=True, help="colour image, or a folder of them")
    parser.add_argument("--depth", required=True, help="depth image (or folder), same size")
    parser.add_argument(
        "--intrinsics", required=True, help="text file: a 3×3 camera matrix or 'fx fy cx cy'"
    )
    masks = parser.add_mutually_exclusive_group(required=True)
    masks.add_argument("--mask", help="binary mask of one object (or a folder of them)")
    masks.add_argument("--instances", help="instance-id mask (or a folder of them)")
    parser.add_argument("--category", help="with --mask: the object's category")
    parser.add_argument("--labels", help="with --instances: id:category pairs, e.g. 1:cup,2:bottle")
    parser.add_argument(
        "--depth-scale",
        type=float,
        default=1000.0,
        help="depth units per metre of integer depth images (default 1000: millimetres)",
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument(
        "--force",
        action="store_true",
        help="write into a non-empty --out folder another verb or you filled",
    )
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--dinov2-weights", help="local DINOv2 weights file the model references")
    parser.add_argument("--seed", type=int, default=0, help="seed of the point choice")


def read_intrinsics(path: str | Path) -> np.ndarray:
    """Read a 3×3 matrix or ``fx fy cx cy`` from a text file as a 3×3 ``K``.

    Raises:
        UserError: The file is missing or does not hold 9 or 4 numbers.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise UserError(f"{path}: cannot read the intrinsics file ({error}).") from None
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise UserError(
            f"{path}: the intrinsics file must hold numbers only: a 3×3 matrix (9 numbers) or "
            "'fx fy cx cy' (4 numbers)."
        ) from None
    if len(values) == 4:
        fx, fy, cx, cy = values
        k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif len(values) == 9:
        k = np.array(values).reshape(3, 3)
    else:
        raise UserError(
            f"{path}: found {len(values)} numbers; expected a 3×3 matrix (9 numbers) or "
            "'fx fy cx cy' (4 numbers)."
        )
    from gce.data.records import check_intrinsics
    from gce.geometry.camera import Intrinsics

    check_intrinsics(Intrinsics.from_matrix(k), str(path))
    return k


def parse_labels(text: str | None) -> dict[int, str]:
    """Parse ``1:cup,2:bottle`` into ``{1: "cup", 2: "bottle"}``.

    Raises:
        UserError: Missing or malformed.
    """
    if not text:
        raise UserError("--instances needs --labels ID:CATEGORY[,ID:CATEGORY...], e.g. 1:cup.")
    labels: dict[int, str] = {}
    for item in text.split(","):
        key, sep, name = item.strip().partition(":")
        if not sep or not key.strip().isdigit() or not name.strip():
            raise UserError(f"--labels: {item!r} is not ID:CATEGORY (e.g. 1:cup,2:bottle).")
        index = int(key)
        if index == 0:
            raise UserError(
                f"--labels: {item!r} labels id 0, which is the background of an instance mask "
                "(every pixel without an object); object ids start at 1."
            )
        if index in labels:
            raise UserError(
                f"--labels: id {index} is labelled twice ({labels[index]!r} and {name.strip()!r}); "
                "give each instance id one category."
            )
        labels[index] = name.strip()
    return labels


def _read(path: Path, flags: int) -> np.ndarray:
    image = cv2.imread(str(path), flags)
    if image is None:
        raise UserError(f"{path}: cannot read the image (missing, truncated or not an image).")
    return image


def read_depth(path: Path) -> np.ndarray:
    """Integer depth (16-bit PNG, NOCS encoding) or float metres (``.npy``)."""
    if path.suffix == ".npy":
        try:
            return np.load(path, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise UserError(f"{path}: cannot read the depth array ({error}).") from None
    from gce.data.records import read_depth_mm

    return read_depth_mm(path)


def read_binary_mask(path: Path) -> np.ndarray:
    """Non-zero pixels of a mask image."""
    image = _read(path, cv2.IMREAD_UNCHANGED)
    return np.asarray((image.reshape(*image.shape[:2], -1) > 0).any(axis=-1))


def read_instances(path: Path) -> np.ndarray:
    """The id map: the only channel, or the red channel of a colour image."""
    image = _read(path, cv2.IMREAD_UNCHANGED)
    return (image[:, :, 2] if image.ndim == 3 else image).astype(np.int64)


def _frames(args: argparse.Namespace) -> list[tuple[str, Path, Path, Path]]:
    rgb, depth = Path(args.rgb), Path(args.depth)
    mask = Path(args.mask or args.instances)
    if not rgb.is_dir():
        return [(rgb.stem, rgb, depth, mask)]
    if not depth.is_dir() or not mask.is_dir():
        raise UserError(
            f"--rgb {rgb} is a folder, so --depth and --{'mask' if args.mask else 'instances'} "
            "must be folders too (frames are matched by file stem)."
        )

    def by_stem(folder: Path) -> dict[str, Path]:
        return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES}

    rgbs, depths, masks = by_stem(rgb), by_stem(depth), by_stem(mask)
    if not rgbs:
        raise UserError(f"{rgb}: no image in this folder.")
    frames = []
    for stem, path in rgbs.items():
        for what, found in (("depth", depths), ("mask", masks)):
            if stem not in found:
                raise UserError(f"{path}: no {what} image named {stem}.* in the {what} folder.")
        frames.append((stem, path, depths[stem], masks[stem]))
    return frames


def _check_size(shape: tuple[int, int], rgb: Path, other: Path, image: np.ndarray) -> None:
    if image.shape[:2] != shape:
        raise UserError(
            f"{other}: the image is {image.shape[:2][::-1]} (w, h) but the colour image {rgb} is "
            f"{shape[::-1]}; they must be registered frames of the same size."
        )


def _as_json(prediction: dict[str, Any]) -> dict[str, Any]:
    return {
        "instance": prediction["instance"],
        "category": prediction["category"],
        "R": np.asarray(prediction["R"]).tolist(),
        "t": np.asarray(prediction["t"]).tolist(),
        "size": np.asarray(prediction["size"]).tolist(),
        "score": prediction["score"],
    }


def run(args: argparse.Namespace) -> int:
    """Predict every frame; write ``poses.json`` and ``overlay.png`` per frame."""
    from gce.delivery.predict import load_model

    if args.mask and not args.category:
        raise UserError("--mask needs --category CATEGORY (the masked object's class).")
    if args.instances and args.category:
        raise UserError("--category goes with --mask; with --instances use --labels.")
    if args.seed < 0:
        raise UserError(f"--seed {args.seed}: must be >= 0 (numpy seeds are non-negative).")
    device = resolve_device(args.device)
    labels = parse_labels(args.labels) if args.instances else {}
    K = read_intrinsics(args.intrinsics)
    frames = _frames(args)
    _read_frame(args, K, frames[0][1], frames[0][2])  # bad input fails before the model loads
    from gce.commands.outputs import output_folder

    with output_folder(args.out, "predict", args.force) as out:
        model = load_model(args.model, device=device, dinov2_weights=args.dinov2_weights)
        names = [args.category] if args.mask else list(labels.values())
        for name in names:
            model.category_id(name, "--category" if args.mask else "--labels")
        _predict_frames(args, model, frames, labels, K, out)
    return 0


def _read_frame(
    args: argparse.Namespace, K: np.ndarray, rgb_path: Path, depth_path: Path
) -> tuple[np.ndarray, np.ndarray]:
    """Read and check one frame's colour and depth images against each other and ``K``."""
    from gce.data.records import check_intrinsics_fit, read_rgb
    from gce.delivery.predict import depth_to_mm
    from gce.geometry.camera import Intrinsics

    rgb = read_rgb(rgb_path)
    depth = read_depth(depth_path)
    shape = rgb.shape[:2]
    _check_size(shape, rgb_path, depth_path, depth)
    check_intrinsics_fit(Intrinsics.from_matrix(K), shape, f"{args.intrinsics} (for {rgb_path})")
    if not (np.nan_to_num(depth) > 0).any():
        raise UserError(
            f"{depth_path}: every depth value is zero or not a number; this frame has no "
            "depth to lift the objects into 3D (give a 16-bit PNG in millimetres, set "
            "--depth-scale, or a float .npy in metres)."
        )
    depth_to_mm(depth, args.depth_scale, str(depth_path))  # units and scale, as predict reads them
    return rgb, depth


def _predict_frames(args: argparse.Namespace, model, frames, labels, K, out: Path) -> None:
    from gce.viz.overlays import draw_prediction_overlay

    single = not Path(args.rgb).is_dir()
    for stem, rgb_path, depth_path, mask_path in frames:
        absent: list[int] = []
        rgb, depth = _read_frame(args, K, rgb_path, depth_path)
        shape = rgb.shape[:2]
        masks: list[np.ndarray] | np.ndarray
        categories: list[str] | dict[int, str]
        if args.mask:
            mask = read_binary_mask(mask_path)
            _check_size(shape, rgb_path, mask_path, mask)
            masks, categories = [mask], [args.category]
        else:
            masks = read_instances(mask_path)
            _check_size(shape, rgb_path, mask_path, masks)
            present = [i for i in labels if (masks == i).any()]
            if not present:
                raise UserError(
                    f"{mask_path}: none of the labelled ids {sorted(labels)} occurs in the "
                    f"instance mask (ids found: {sorted(set(np.unique(masks).tolist()) - {0})})."
                )
            categories = {i: labels[i] for i in present}
            absent = [i for i in labels if i not in present]
        predictions = model.predict(
            rgb,
            depth,
            K,
            masks,
            categories,
            depth_scale=args.depth_scale,
            seed=args.seed,
            name=str(mask_path if args.mask else rgb_path),
        )
        target = out if single else out / stem
        target.mkdir(parents=True, exist_ok=True)
        record = {
            "frame": stem,
            "rgb": str(rgb_path),
            "intrinsics": K.tolist(),
            "objects": [_as_json(p) for p in predictions],
        }
        (target / "poses.json").write_text(json.dumps(record, indent=2))
        overlay = draw_prediction_overlay(rgb, K, [], predictions)
        cv2.imwrite(str(target / "overlay.png"), overlay[:, :, ::-1])
        note = f" (labelled ids not in this frame: {absent})" if absent else ""
        sys.stderr.write(f"{stem}: {len(predictions)} object(s) -> {target / 'poses.json'}{note}\n")
