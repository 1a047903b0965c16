"""SynthCat difficulty: how partial each observation is, with named presets.

GCE-Pose is about partial observations (paper §1, §3.1: the observed cloud is one view of the
object); SynthCat makes partiality a controlled variable. A :class:`Difficulty` sets

- **occluders**: plain-coloured boxes and cylinders (instance id 0, like the table) that stand
  on the table between the camera and a chosen object and hide a drawn fraction of its height;
- **truncation**: a camera pan that pushes one object across the image border by a chosen
  fraction of its projected width (the other objects' centres stay in the image);
- **transparent categories**: their pixels lose depth with a given probability, as glass does
  with time-of-flight and structured-light sensors (HouseCat6D's ``glass`` category);
- **sensor noise**: a multiplier of the Kinect depth-noise model and of the RGB pixel noise.

Each frame's label records every instance's visible fraction (``visib_fract``, as BOP's: the
instance's visible mask pixels over the pixels of its unoccluded render; see
:func:`gce.data.synthcat.scenes.visible_fractions`). The preset ``clean`` is the generator as it
was before difficulty existed (sensor noise only), byte for byte; ``moderate`` and ``hard`` add
the effects above. :class:`DifficultyConfig` is the recipe / CLI form: a preset plus optional
per-field overrides. ``docs/synthcat.md`` lists the presets.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from gce.config.schema import NON_NEGATIVE, POSITIVE, PROBABILITY, Range, bounded
from gce.errors import UserError

OPEN_FRACTION = Range(0, 1, low_open=True, high_open=True)
"""``in (0, 1)``: a cut fraction (0 cuts nothing, 1 pushes the object out of the image)."""


@dataclass(frozen=True)
class Difficulty:
    """Resolved difficulty of a SynthCat dataset (recorded in ``synthcat.json``).

    Attributes:
        preset: Name of the preset it came from (``custom`` is never a preset; overrides
            keep the preset's name and are listed in the manifest's fields).
        occluders: (min, max) occluders per frame.
        occluder_height: (min, max) fraction of its target's height an occluder hides: its top
            lies on the line of sight from the camera to that height of the target.
        occluder_width: (min, max) occluder half-width relative to its target's footprint radius.
        truncation: Probability that a frame is panned so one object crosses the image border.
        truncation_cut: (min, max) fraction of that object's projected width pushed outside.
        transparent: Categories whose pixels lose depth (HouseCat6D's transparent ``glass``).
        transparent_depth_missing: Probability that a pixel of a transparent object has no depth.
        noise_scale: Multiplier of the depth-noise σ and of the RGB noise σ (1 = the Kinect
            model of :func:`~gce.data.synthcat.scenes.add_depth_noise`).
    """

    preset: str = "clean"
    occluders: tuple[int, int] = (0, 0)
    occluder_height: tuple[float, float] = (0.3, 0.8)
    occluder_width: tuple[float, float] = (0.5, 1.0)
    truncation: float = 0.0
    truncation_cut: tuple[float, float] = (0.2, 0.5)
    transparent: tuple[str, ...] = ()
    transparent_depth_missing: float = 0.0
    noise_scale: float = 1.0

    @property
    def occludes(self) -> bool:
        """Whether frames may hold occluders."""
        return self.occluders[1] > 0

    @property
    def drops_transparent_depth(self) -> bool:
        """Whether transparent categories lose depth."""
        return bool(self.transparent) and self.transparent_depth_missing > 0

    def validate(self, categories: tuple[str, ...] | None = None) -> None:
        """Raise :class:`UserError` naming the first invalid field.

        Args:
            categories: Known category names, to check ``transparent`` against.
        """
        lo, hi = self.occluders
        if int(lo) != lo or int(hi) != hi or lo < 0 or hi < lo:
            raise UserError(
                f"SynthCat difficulty: occluders = {self.occluders} is not a (min, max) range "
                "of counts >= 0, e.g. (0, 2)."
            )
        ranges = (
            ("occluder_height", self.occluder_height),
            ("occluder_width", self.occluder_width),
            ("truncation_cut", self.truncation_cut),
        )
        for name, (a, b) in ranges:
            if not 0 < a <= b:
                raise UserError(
                    f"SynthCat difficulty: {name} = ({a}, {b}) must be a range 0 < min <= max."
                )
        if self.truncation_cut[1] >= 1:
            raise UserError(
                f"SynthCat difficulty: truncation_cut = {self.truncation_cut} must stay below 1 "
                "(a cut of 1 pushes the object out of the image)."
            )
        for name, value in (
            ("truncation", self.truncation),
            ("transparent_depth_missing", self.transparent_depth_missing),
        ):
            if not 0 <= value <= 1:
                raise UserError(f"SynthCat difficulty: {name} = {value} must lie in [0, 1].")
        if self.noise_scale < 0:
            raise UserError(f"SynthCat difficulty: noise_scale = {self.noise_scale} must be >= 0.")
        if categories is not None:
            unknown = [c for c in self.transparent if c not in categories]
            if unknown:
                raise UserError(
                    f"SynthCat difficulty: transparent categories {unknown} are unknown; "
                    f"choose from {list(categories)}."
                )


PRESETS: dict[str, Difficulty] = {
    "clean": Difficulty(preset="clean"),
    "moderate": Difficulty(
        preset="moderate",
        occluders=(0, 2),
        occluder_height=(0.2, 0.6),
        occluder_width=(0.4, 0.8),
        truncation=0.3,
        truncation_cut=(0.15, 0.45),
        transparent=("glass",),
        transparent_depth_missing=0.6,
        noise_scale=1.5,
    ),
    "hard": Difficulty(
        preset="hard",
        occluders=(1, 3),
        occluder_height=(0.4, 0.9),
        occluder_width=(0.6, 1.0),
        truncation=0.6,
        truncation_cut=(0.3, 0.7),
        transparent=("glass",),
        transparent_depth_missing=0.9,
        noise_scale=2.5,
    ),
}
"""The named presets: ``clean`` (sensor noise only, the generator's historic output),
``moderate`` (the demo recipe's) and ``hard``."""


@dataclass
class DifficultyConfig:
    """Recipe / CLI form of a difficulty: a preset and optional per-field overrides.

    Attributes:
        preset: ``clean``, ``moderate`` or ``hard``.
        occluders: Overrides :attr:`Difficulty.occluders` (None: the preset's).
        occluder_height: Overrides :attr:`Difficulty.occluder_height`.
        occluder_width: Overrides :attr:`Difficulty.occluder_width`.
        truncation: Overrides :attr:`Difficulty.truncation`.
        truncation_cut: Overrides :attr:`Difficulty.truncation_cut`.
        transparent: Overrides :attr:`Difficulty.transparent`.
        transparent_depth_missing: Overrides :attr:`Difficulty.transparent_depth_missing`.
        noise_scale: Overrides :attr:`Difficulty.noise_scale`.
    """

    preset: str = "clean"
    occluders: tuple[int, int] | None = bounded(None, NON_NEGATIVE)
    occluder_height: tuple[float, float] | None = bounded(None, POSITIVE)
    occluder_width: tuple[float, float] | None = bounded(None, POSITIVE)
    truncation: float | None = bounded(None, PROBABILITY)
    truncation_cut: tuple[float, float] | None = bounded(None, OPEN_FRACTION)
    transparent: list[str] | None = None
    transparent_depth_missing: float | None = bounded(None, PROBABILITY)
    noise_scale: float | None = bounded(None, NON_NEGATIVE)

    def resolve(self) -> Difficulty:
        """The preset with the overrides applied."""
        return resolve_difficulty(self)


def resolve_difficulty(value: str | Difficulty | DifficultyConfig | dict | None) -> Difficulty:
    """A :class:`Difficulty` from a preset name, a config, a mapping or one already resolved.

    Raises:
        UserError: Unknown preset or field.
    """
    if value is None:
        return PRESETS["clean"]
    if isinstance(value, Difficulty):
        return value
    if isinstance(value, str):
        value = DifficultyConfig(preset=value)
    if isinstance(value, dict):
        names = {f.name for f in dataclasses.fields(DifficultyConfig)}
        unknown = sorted(set(value) - names)
        if unknown:
            raise UserError(
                f"SynthCat difficulty: unknown field(s) {unknown}; known: {sorted(names)}."
            )
        value = DifficultyConfig(**value)
    if value.preset not in PRESETS:
        raise UserError(
            f"SynthCat difficulty preset {value.preset!r} is unknown; choose one of "
            f"{', '.join(PRESETS)}."
        )
    base = PRESETS[value.preset]
    changes = {}
    for f in dataclasses.fields(DifficultyConfig):
        given = getattr(value, f.name)
        if f.name == "preset" or given is None:
            continue
        if f.name in ("occluders",):
            given = tuple(int(v) for v in given)
        elif isinstance(given, list | tuple):
            given = tuple(float(v) for v in given) if f.name != "transparent" else tuple(given)
        else:
            given = float(given)
        changes[f.name] = given
    return dataclasses.replace(base, **changes)


__all__ = ["PRESETS", "Difficulty", "DifficultyConfig", "resolve_difficulty"]
