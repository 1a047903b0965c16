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

Randomness is seeded from ``(seed, epoch, first sample index)`` of the batch.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import kornia.augmentation as K
import torch
from kornia.color import hsv_to_rgb, rgb_to_hsv
from torch import Tensor

from gce.geometry.rotations import euler_xyz_to_matrix

__all__ = [
    "AugmentConfig",
    "BatchAugmenter",
    "identity_transform",
    "pose_to_augmented",
    "pose_to_camera",
    "transform_points",
]

_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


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
    color_jitter: tuple[float, ...] = (0.4, 0.4, 0.4, 0.3)
    hsv_boost: bool = True
    sharpen_p: float = 0.2
    motion_blur_p: float = 0.2
    gaussian_blur_p: float = 0.2
    pixel_noise: bool = True
    geometric: bool = True
    geometric_p: float = 1.0
    rotation_deg: float = 20.0
    scale_range: tuple[float, ...] = (0.8, 1.2)
    shift: float = 0.02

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
        seed: Base seed; each batch's draws are seeded from (seed, epoch, first index).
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

    def _batch_seed(self, batch: dict[str, Any]) -> int:
        epoch = int(batch["epoch"][0]) if "epoch" in batch else 0
        first = int(batch["index"][0]) if "index" in batch else 0
        return (self.seed * 1_000_003 + epoch * 10_007 + first) % (2**63)

    def __call__(self, batch: dict[str, Any]) -> dict[str, Any]:
        """Augment ``batch`` in place (and return it); adds the transform entries."""
        points = batch["points"]
        b, device, dtype = points.shape[0], points.device, points.dtype
        batch["points_camera"] = points
        batch["center"] = points.mean(dim=1)
        batch.update(identity_transform(b, device, dtype))
        if not (self.config.photometric or self.config.geometric):
            return batch
        seed = self._batch_seed(batch)
        devices = [device] if device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(seed)
            generator = torch.Generator(device=device).manual_seed(seed)
            if self.config.geometric:
                self._geometric(batch, generator)
            if self.config.photometric and "rgb" in batch:
                batch["rgb"] = self._photometric(batch["rgb"], generator)
        return batch

    def _geometric(self, batch: dict[str, Any], generator: torch.Generator) -> None:
        cfg, points = self.config, batch["points"]
        b, device, dtype = points.shape[0], points.device, points.dtype

        def uniform(shape: tuple[int, ...], lo: float, hi: float) -> Tensor:
            u = torch.rand(shape, generator=generator, device=device, dtype=dtype)
            return lo + (hi - lo) * u

        delta_t = uniform((b, 3), -cfg.shift, cfg.shift)
        angles = uniform((b, 3), -cfg.rotation_deg, cfg.rotation_deg) * (math.pi / 180.0)
        delta_r = euler_xyz_to_matrix(angles)
        delta_s = uniform((b,), *cfg.scale_range)
        if cfg.geometric_p < 1.0:
            keep = uniform((b,), 0.0, 1.0) < cfg.geometric_p
            delta_t = torch.where(keep[:, None], delta_t, torch.zeros_like(delta_t))
            angles = torch.where(keep[:, None], angles, torch.zeros_like(angles))
            delta_r = euler_xyz_to_matrix(angles)
            delta_s = torch.where(keep, delta_s, torch.ones_like(delta_s))
        center = batch["center"]
        ra = delta_r.transpose(1, 2)
        sa = 1.0 / delta_s
        ta = center - sa[:, None] * ((center + delta_t)[:, None, :] @ delta_r)[:, 0]
        batch["aug_rotation"], batch["aug_scale"], batch["aug_translation"] = ra, sa, ta
        batch["points"] = transform_points(points, ra, sa, ta)

    def _photometric(self, rgb: Tensor, generator: torch.Generator) -> Tensor:
        cfg = self.config
        mean = rgb.new_tensor(_MEAN)[None, :, None, None]
        std = rgb.new_tensor(_STD)[None, :, None, None]
        image = (rgb * std + mean).clamp(0.0, 1.0)
        b = image.shape[0]
        if self._jitter is not None:
            image = self._jitter(image)
        if cfg.hsv_boost:
            hsv = rgb_to_hsv(image)
            sat = 1.25 + 0.2 * torch.rand(b, generator=generator, device=image.device)
            val = 1.15 + 0.2 * torch.rand(b, generator=generator, device=image.device)
            hsv = torch.stack(
                (
                    hsv[:, 0],
                    (hsv[:, 1] * sat[:, None, None]).clamp(0, 1),
                    (hsv[:, 2] * val[:, None, None]).clamp(0, 1),
                ),
                dim=1,
            )
            image = hsv_to_rgb(hsv)
        image = self._sharpen(image)
        image = self._motion(image)
        image = self._blur5(self._blur3(image))
        if cfg.pixel_noise:
            small = torch.rand(b, generator=generator, device=image.device) < 0.8
            high = torch.where(small, 15, 25).to(image.device)
            sigma = (torch.rand(b, generator=generator, device=image.device) * high).floor() / 255
            noise = torch.randn(image.shape, generator=generator, device=image.device)
            image = image + noise * sigma[:, None, None, None]
            extra = torch.rand(b, generator=generator, device=image.device) < 0.2
            noise = torch.randn(image.shape, generator=generator, device=image.device)
            image = image + noise * (7.0 / 255) * extra[:, None, None, None]
        image = image.clamp(0.0, 1.0)
        return (image - mean) / std
