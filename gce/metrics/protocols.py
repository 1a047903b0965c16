"""Per-dataset evaluation protocols as data (docs/reference-behaviour.md#protocol-grids).

A protocol names the classes in id order (id 0 = background is implicit), the classes whose
pose is evaluated as symmetric about y (20-step IoU search, y-axis rotation error), the class
whose per-GT handle visibility is read (a GT of that class with visibility 0 is treated as
symmetric; NOCS ``mug``), and the default threshold grid. Differences between NOCS and
HouseCat6D live here, not in code branches.
"""

from __future__ import annotations

import dataclasses

from gce.categories import (
    HOUSECAT6D_CATEGORIES,
    HOUSECAT6D_SYMMETRIC,
    NOCS_CATEGORIES,
    NOCS_SYMMETRIC,
)
from gce.errors import UserError


@dataclasses.dataclass(frozen=True)
class Protocol:
    """One dataset's evaluation protocol.

    Attributes:
        name: Protocol name used on the command line.
        classes: Class names for ids 1..C in order (background excluded).
        symmetric: Classes evaluated as symmetric about their y axis.
        handle_class: Class whose ``gt_handle_visibility`` is read (visibility 0 → symmetric),
            or None when handle visibility is forced to 1 (HouseCat6D).
        degrees: Default rotation thresholds (degrees); 360 is appended by the protocol.
        shifts_cm: Default translation thresholds (cm); 100 is appended by the protocol.
        iou_thresholds: Default 3D IoU thresholds.
        iou_variants: IoU variants reported when the user does not pick one.
        reference: Where the protocol comes from (shown in table headers).
    """

    name: str
    classes: tuple[str, ...]
    symmetric: frozenset[str]
    handle_class: str | None
    degrees: tuple[float, ...]
    shifts_cm: tuple[float, ...]
    iou_thresholds: tuple[float, ...]
    iou_variants: tuple[str, ...]
    reference: str

    @property
    def synset_names(self) -> tuple[str, ...]:
        """Class names with ``BG`` prepended, indexed by class id as in result files."""
        return ("BG", *self.classes)

    def symmetry_description(self) -> str:
        """One line naming the symmetry table, for table headers."""
        names = ", ".join(c for c in self.classes if c in self.symmetric)
        if self.handle_class is not None:
            names += f" (+ {self.handle_class} with handle_visibility 0)"
        else:
            names += " (handle visibility forced to 1)"
        return names


IOU_POSE_THRESHOLD = 0.1
"""IoU threshold at which predictions and GTs must be matched to enter the pose APs."""

PROTOCOLS: dict[str, Protocol] = {
    "nocs": Protocol(
        name="nocs",
        classes=NOCS_CATEGORIES,
        symmetric=NOCS_SYMMETRIC,
        handle_class="mug",
        degrees=(5, 10),
        shifts_cm=(2, 5),
        iou_thresholds=(0.10, 0.25, 0.50, 0.75),
        iou_variants=("legacy",),
        reference="AG-Pose utils/evaluation_utils.py compute_independent_mAP (NOCS lineage)",
    ),
    "housecat6d": Protocol(
        name="housecat6d",
        classes=HOUSECAT6D_CATEGORIES,
        symmetric=HOUSECAT6D_SYMMETRIC,
        handle_class=None,
        degrees=(5, 10),
        shifts_cm=(2, 5, 10),
        iou_thresholds=(0.10, 0.25, 0.50, 0.75),
        iou_variants=("legacy", "corrected"),
        reference="HouseCat6D VI-Net utils/evaluation_utils.py evaluate_housecat (+ CATRE IoU)",
    ),
}
"""Built-in protocols by name."""


def get_protocol(name: str | Protocol) -> Protocol:
    """Look up a protocol by name.

    Args:
        name: ``"nocs"`` or ``"housecat6d"`` (or a :class:`Protocol`, returned as is).

    Returns:
        The protocol.

    Raises:
        UserError: The name is unknown.
    """
    if isinstance(name, Protocol):
        return name
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise UserError(
            f"unknown evaluation protocol {name!r}; choose one of: {', '.join(PROTOCOLS)}."
        ) from None
