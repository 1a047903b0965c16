"""Rendering-free, batched, on-device augmentation (``on_after_batch_transfer``).

Photometric (RGB crops only; kornia), following AG-Pose's training pipeline
(docs/reference-behaviour.md#colour-augmentation): ColorJitter(0.4, 0.4, 0.4, hue 0.3); the HSV
boost of ``rgb_add_noise``
(saturation ×U(1.25, 1.45), value ×U(1.15, 1.35)); sharpen, motion blur and Gaussian blur with
p 0.2 each; pixel noise σ = randint(15)/255 (p 0.8) or randint(25)/255, plus N(0, 7/255) with
p 0.2. Each step has a switch / probability in :class:`AugmentConfig`.

3D (points only; docs/reference-behaviour.md#in-model-3d-augmentation): per sample Δt ~ U(±2 cm)³,
Euler angles ~ U(±20°) with
Δr = Rx·Ry·Rz, Δs ~ U(0.8, 1.2); with c the centroid of the observed points,

    p_aug = Δrᵀ (p − c − Δt) / Δs + c,

so ``p_aug − c`` is exactly AG-Pose's augmented, centred cloud. The batch carries the
similarity ``p_aug = s_A·R_A·p + t_A`` (``aug_rotation`` R_A = Δrᵀ, ``aug_scale`` s_A = 1/Δs,
``aug_translation`` t_A) and ``center`` = c. **The network must centre with
``batch["center"]``**, not with the mean of ``points`` (re-centring would cancel Δt, which
AG-Pose's network does not). :func:`pose_to_camera` maps a pose predicted in the augmented
frame back to the camera frame (AG-Pose ``model/Net.py``: R̂ = Δr·r, t̂ = Δt + Δs·Δr·t + c,
ŝ = Δs·s); labels in the batch are never changed. The un-augmented points stay in
``points_camera``. With augmentation off the transform is the identity, so the pose task has
one code path.

Randomness is seeded **per sample** from ``(seed, epoch, sample index)``, as the rest of the data
path is: a sample draws the same augmentation whichever batch, batch size or process it lands
in, so DDP at equal global batch trains as one process with augmentation on. The draws stay
batched where kornia allows: each step's parameters are generated per sample (shape ``1``
under that sample's seed) and concatenated, and one batched call applies them; only kornia's
per-batch choices (ColorJitter's order of the four adjustments, the motion-blur kernel size)
split the batch into groups of equal choice. The cost is measured in ``docs/performance.md``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import kornia.augmentation as K
import numpy as np
import torch
from kornia.color import hsv_to_rgb, rgb_to_hsv
from torch import Tensor

from gce.config.schema import NON_NEGATIVE, POSITIVE, PROBABILITY, bounded
from gce.geometry.rotations import euler_xyz_to_matrix

__all__ = [
    "AugmentConfig",
    "BatchAugmenter",
    "identity_transform",
    "pose_to_augmented",
    "pose_to_camera",
    "transform_points",
]

_AUGMENT_STREAM = 0x41554721
"""Fourth entry of the per-sample seed sequence, apart from the sample's own draws."""

_SCALARS_PER_SAMPLE = 8
"""Geometric draws per sample: Δt (3), Euler angles (3), Δs, the geometric_p coin."""

_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def _check_jitter(value: tuple[float, ...]) -> str | None:
    """Why ``color_jitter`` is not ColorJitter's (brightness, contrast, saturation, hue)."""
    if len(value) != 4:
        return f"{list(value)} has {len(value)} values; give brightness, contrast, saturation, hue."
    if min(value) < 0 or value[3] > 0.5:
        return f"{list(value)} is out of range: each value >= 0, and the hue (last) <= 0.5."
    return None


@dataclasses.dataclass
class AugmentConfig:
    """Augmentation of one split (defaults: AG-Pose training).

    Attributes:
        photometric: Apply the RGB steps below.
        color_jitter: Brightness, contrast, saturation, hue of ColorJitter (all 0: off).
        hsv_boost: AG-Pose's always-on saturation / value boost.
        sharpen_p: Probability of sharpening.
        motion_blur_p: Probability of a motion blur (kernel 3-15 px).
        gaussian_blur_p: Probability of a Gaussian blur (3×3 or 5×5, σ up to 1).
        pixel_noise: Add AG-Pose's per-pixel Gaussian noise.
        geometric: Apply the 3D point augmentation.
        geometric_p: Probability per sample of the 3D augmentation (the paper's shape stage 2
            rotates with p 0.5; AG-Pose always augments).
        rotation_deg: Half-range of each Euler angle, degrees.
        scale_range: Range of the isotropic scale Δs.
        shift: Half-range of each component of Δt, metres.
    """

    photometric: bool = True
    color_jitter: tuple[float, ...] = dataclasses.field(
        default=(0.4, 0.4, 0.4, 0.3), metadata={"check": _check_jitter}
    )
    hsv_boost: bool = True
    sharpen_p: float = bounded(0.2, PROBABILITY)
    motion_blur_p: float = bounded(0.2, PROBABILITY)
    gaussian_blur_p: float = bounded(0.2, PROBABILITY)
    pixel_noise: bool = True
    geometric: bool = True
    geometric_p: float = bounded(1.0, PROBABILITY)
    rotation_deg: float = bounded(20.0, (0, 180))
    scale_range: tuple[float, ...] = bounded((0.8, 1.2), POSITIVE)
    shift: float = bounded(0.02, NON_NEGATIVE)

    @classmethod
    def off(cls) -> AugmentConfig:
        """No augmentation (validation and test)."""
        return cls(photometric=False, geometric=False)


def transform_points(
    points: Tensor, rotation: Tensor, scale: Tensor, translation: Tensor
) -> Tensor:
    """Apply ``p ↦ s·R·p + t`` to ``points (B,N,3)``; ``R (B,3,3)``, ``s (B,)``, ``t (B,3)``."""
    return scale[:, None, None] * points @ rotation.transpose(1, 2) + translation[:, None, :]


def identity_transform(
    batch_size: int, device: torch.device, dtype: torch.dtype
) -> dict[str, Tensor]:
    """The identity augmentation transform as batch entries."""
    return {
        "aug_rotation": torch.eye(3, device=device, dtype=dtype).expand(batch_size, 3, 3).clone(),
        "aug_scale": torch.ones(batch_size, device=device, dtype=dtype),
        "aug_translation": torch.zeros(batch_size, 3, device=device, dtype=dtype),
    }


def pose_to_camera(
    rotation: Tensor, translation: Tensor, size: Tensor, batch: dict[str, Any]
) -> tuple[Tensor, Tensor, Tensor]:
    """Map a pose predicted in the augmented frame back to the camera frame.

    Args:
        rotation: ``(B, 3, 3)`` predicted rotation in the augmented frame.
        translation: ``(B, 3)`` predicted object centre in the augmented frame.
        size: ``(B, 3)`` predicted metric size in the augmented frame.
        batch: The batch carrying ``aug_rotation``, ``aug_scale``, ``aug_translation``.

    Returns:
        ``(R, t, s)`` in the original camera frame.
    """
    ra, sa, ta = batch["aug_rotation"], batch["aug_scale"], batch["aug_translation"]
    r = ra.transpose(1, 2) @ rotation
    t = ((translation - ta)[:, None, :] @ ra)[:, 0] / sa[:, None]
    return r, t, size / sa[:, None]


def pose_to_augmented(
    rotation: Tensor, translation: Tensor, size: Tensor, batch: dict[str, Any]
) -> tuple[Tensor, Tensor, Tensor]:
    """Map a camera-frame pose (e.g. the GT) into the augmented frame (inverse of the above)."""
    ra, sa, ta = batch["aug_rotation"], batch["aug_scale"], batch["aug_translation"]
    r = ra @ rotation
    t = sa[:, None] * (translation[:, None, :] @ ra.transpose(1, 2))[:, 0] + ta
    return r, t, size * sa[:, None]


class BatchAugmenter:
    """Applies one split's :class:`AugmentConfig` to a collated batch on its device.

    Args:
        config: What to apply.
        seed: Base seed; each sample's draws are seeded from (seed, epoch, sample index).
    """

    def __init__(self, config: AugmentConfig, seed: int = 0) -> None:
        self.config = config
        self.seed = seed
        jitter = config.color_jitter
        self._jitter: K.ColorJitter | None = None
        if any(jitter):
            brightness, contrast, saturation, hue = jitter
            self._jitter = K.ColorJitter(brightness, contrast, saturation, hue, p=1.0)
        self._sharpen = K.RandomSharpness(sharpness=(0.0, 1.0), p=config.sharpen_p)
        self._motion = K.RandomMotionBlur(
            kernel_size=(3, 15), angle=180.0, direction=(-1.0, 1.0), p=config.motion_blur_p
        )
        self._blur3 = K.RandomGaussianBlur((3, 3), (0.1, 1.0), p=config.gaussian_blur_p * 0.8)
        self._blur5 = K.RandomGaussianBlur((5, 5), (0.1, 1.0), p=config.gaussian_blur_p * 0.2)

    def sample_seeds(self, batch: dict[str, Any]) -> list[tuple[int, int, int]]:
        """Per sample, three 63-bit seeds (scalar draws, kornia parameters, noise images).

        From ``numpy.random.SeedSequence([seed, epoch, index, stream])``; a batch without
        ``index`` (e.g. a hand-built one) numbers its samples 0, 1, ... in batch order.
        """
        b = batch["points"].shape[0]
        epochs = _per_sample(batch.get("epoch"), [0] * b)
        indices = _per_sample(batch.get("index"), list(range(b)))
        seeds = []
        for epoch, index in zip(epochs, indices, strict=True):
            words = np.random.SeedSequence(
                [self.seed, epoch, index, _AUGMENT_STREAM]
            ).generate_state(6, np.uint64)
            scalars, kornia, noise = (int(w) & (2**63 - 1) for w in words[::2])
            seeds.append((scalars, kornia, noise))
        return seeds

    def __call__(self, batch: dict[str, Any]) -> dict[str, Any]:
        """Augment ``batch`` in place (and return it); adds the transform entries."""
        points = batch["points"]
        b, device, dtype = points.shape[0], points.device, points.dtype
        batch["points_camera"] = points
        batch["center"] = points.mean(dim=1)
        batch.update(identity_transform(b, device, dtype))
        if not (self.config.photometric or self.config.geometric):
            return batch
        seeds = self.sample_seeds(batch)
        if self.config.geometric:
            self._geometric(batch, seeds)
        if self.config.photometric and "rgb" in batch:
            devices = [device] if device.type == "cuda" else []
            with torch.random.fork_rng(devices=devices):  # kornia draws from the global RNG
                batch["rgb"] = self._photometric(batch["rgb"], seeds)
        return batch

    def _geometric(self, batch: dict[str, Any], seeds: list[tuple[int, int, int]]) -> None:
        cfg, points = self.config, batch["points"]
        device, dtype = points.device, points.dtype
        u = torch.stack(
            [
                torch.rand(
                    _SCALARS_PER_SAMPLE,
                    generator=torch.Generator().manual_seed(seed[0]),
                    dtype=torch.float64,
                )
                for seed in seeds
            ]
        ).to(device=device, dtype=dtype)

        def uniform(columns: slice | int, lo: float, hi: float) -> Tensor:
            return lo + (hi - lo) * u[:, columns]

        delta_t = uniform(slice(0, 3), -cfg.shift, cfg.shift)
        angles = uniform(slice(3, 6), -cfg.rotation_deg, cfg.rotation_deg) * (math.pi / 180.0)
        delta_s = uniform(6, *cfg.scale_range)
        if cfg.geometric_p < 1.0:
            keep = u[:, 7] < cfg.geometric_p
            delta_t = torch.where(keep[:, None], delta_t, torch.zeros_like(delta_t))
            angles = torch.where(keep[:, None], angles, torch.zeros_like(angles))
            delta_s = torch.where(keep, delta_s, torch.ones_like(delta_s))
        delta_r = euler_xyz_to_matrix(angles)
        center = batch["center"]
        ra = delta_r.transpose(1, 2)
        sa = 1.0 / delta_s
        ta = center - sa[:, None] * ((center + delta_t)[:, None, :] @ delta_r)[:, 0]
        batch["aug_rotation"], batch["aug_scale"], batch["aug_translation"] = ra, sa, ta
        batch["points"] = transform_points(points, ra, sa, ta)

    def _kornia_params(
        self, image: Tensor, seeds: list[tuple[int, int, int]]
    ) -> list[dict[str, Tensor]]:
        """Every kornia step's parameters, drawn per sample and concatenated over the batch."""
        steps = self._kornia_steps()
        per_step: list[list[dict[str, Tensor]]] = [[] for _ in steps]
        one = torch.Size((1, *image.shape[1:]))
        for seed in seeds:
            torch.manual_seed(seed[1])
            for j, step in enumerate(steps):
                per_step[j].append(step.forward_parameters(one))
        merged = []
        for draws in per_step:
            params: dict[str, Tensor] = {}
            for key in draws[0]:
                if key == "forward_input_shape":
                    params[key] = torch.tensor(image.shape, dtype=draws[0][key].dtype)
                elif key in ("order", "idx"):  # per-batch choices: one row per sample
                    params[key] = torch.stack([d[key] for d in draws])
                else:
                    params[key] = torch.cat([d[key] for d in draws])
            merged.append(params)
        return merged

    def _kornia_steps(self) -> list[Any]:
        steps = [] if self._jitter is None else [self._jitter]
        return [*steps, self._sharpen, self._motion, self._blur3, self._blur5]

    def _jitter_per_sample(self, image: Tensor, params: dict[str, Tensor]) -> Tensor:
        """ColorJitter with each sample's own order: one batched call per distinct order."""
        assert self._jitter is not None
        out = image.clone()
        orders = params["order"]
        for order in torch.unique(orders, dim=0):
            rows = (orders == order).all(dim=1).nonzero().flatten()
            sub = {
                k: v[rows] for k, v in params.items() if k not in ("order", "forward_input_shape")
            }
            sub["order"] = order
            sub["forward_input_shape"] = torch.tensor((len(rows), *image.shape[1:]))
            rows = rows.to(image.device)
            out[rows] = self._jitter(image[rows], params=_to(sub, image.device))
        return out

    def _motion_per_sample(self, image: Tensor, params: dict[str, Tensor]) -> Tensor:
        """Motion blur with each sample's own kernel size: one batched call per size."""
        out = image.clone()
        apply = params["batch_prob"] > 0.5
        sizes = params["ksize_factor"]
        for size in torch.unique(sizes[apply]):
            rows = (apply & (sizes == size)).nonzero().flatten()
            sub = {
                "ksize_factor": sizes[rows],
                "angle_factor": params["angle_factor"][rows],
                "direction_factor": params["direction_factor"][rows],
                "idx": torch.zeros(1, dtype=torch.long),
                "batch_prob": torch.ones(len(rows), dtype=torch.bool),
                "forward_input_shape": torch.tensor((len(rows), *image.shape[1:])),
            }
            rows = rows.to(image.device)
            out[rows] = self._motion(image[rows], params=_to(sub, image.device))
        return out

    def _photometric(self, rgb: Tensor, seeds: list[tuple[int, int, int]]) -> Tensor:
        cfg = self.config
        mean = rgb.new_tensor(_MEAN)[None, :, None, None]
        std = rgb.new_tensor(_STD)[None, :, None, None]
        image = (rgb * std + mean).clamp(0.0, 1.0)
        device = image.device
        params = self._kornia_params(image, seeds)
        if self._jitter is not None:
            image = self._jitter_per_sample(image, params.pop(0))
        sharpen, motion, blur3, blur5 = params
        # Draws of the HSV boost and the pixel noise: 5 scalars per sample, on the CPU.
        u = torch.stack(
            [torch.rand(5, generator=torch.Generator().manual_seed(s[2])) for s in seeds]
        ).to(device)
        if cfg.hsv_boost:
            sat, val = 1.25 + 0.2 * u[:, 0], 1.15 + 0.2 * u[:, 1]
            hsv = rgb_to_hsv(image)
            hsv = torch.stack(
                (
                    hsv[:, 0],
                    (hsv[:, 1] * sat[:, None, None]).clamp(0, 1),
                    (hsv[:, 2] * val[:, None, None]).clamp(0, 1),
                ),
                dim=1,
            )
            image = hsv_to_rgb(hsv)
        image = self._sharpen(image, params=_to(sharpen, device))
        image = self._motion_per_sample(image, motion)
        image = self._blur5(
            self._blur3(image, params=_to(blur3, device)), params=_to(blur5, device)
        )
        if cfg.pixel_noise:
            small = u[:, 2] < 0.8
            high = torch.where(small, 15, 25).to(device)
            sigma = (u[:, 3] * high).floor() / 255
            extra = u[:, 4] < 0.2
            # Two noise images per sample from its own stream (contiguous per sample: the
            # in-place normal_ of a strided view is many times slower).
            noise = torch.empty((image.shape[0], 2, *image.shape[1:]), device=device)
            for i, seed in enumerate(seeds):
                generator = torch.Generator(device=device).manual_seed(seed[2] ^ 1)
                noise[i].normal_(generator=generator)
            noise = noise.to(image.dtype)
            image = image + noise[:, 0] * sigma[:, None, None, None]
            image = image + noise[:, 1] * (7.0 / 255) * extra[:, None, None, None]
        image = image.clamp(0.0, 1.0)
        return (image - mean) / std


def _per_sample(values: Any, fallback: list[int]) -> list[int]:
    """A batch entry as one int per sample (a scalar is repeated); ``fallback`` when absent."""
    if values is None:
        return fallback
    flat = torch.as_tensor(values).flatten().tolist()
    if len(flat) == 1:
        flat = flat * len(fallback)
    if len(flat) != len(fallback):
        raise ValueError(
            f"batch entry has {len(flat)} values for a batch of {len(fallback)} samples"
        )
    return [int(v) for v in flat]


def _to(params: dict[str, Tensor], device: torch.device) -> dict[str, Tensor]:
    return {k: v.to(device) for k, v in params.items()}
