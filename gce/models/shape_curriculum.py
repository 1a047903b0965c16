"""The stage-1 curriculum: prototype → scale → basis_1 … basis_D (paper appendix).

The paper follows Loiseau et al.: optimise the prototype first, then add the deformation basis
vectors one at a time. In gce the anisotropic scale gets its
own phase between the two (Loiseau activates alignment before the fields).

A phase ends on a **loss plateau** — ``patience`` consecutive epochs without a relative
improvement of more than ``tolerance`` over the best loss so far, the best carried across
phases as in Loiseau's ``auto`` activator but with a real tolerance (Loiseau's parser turns
its 1e-4 into 0, docs/reference-behaviour.md#stage-1-curriculum) — or at a per-phase epoch cap
(about 100
epochs, so every basis is active by epoch ~600 of 1000). The last phase runs to the end.
Every phase start is recorded (:attr:`PlateauCurriculum.history`) and every epoch loss
(:attr:`PlateauCurriculum.losses`), so the schedule can be logged and stored with the artifact.
"""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ["PhaseRecord", "PlateauCurriculum", "phase_names", "phase_state"]


def phase_names(num_basis: int, scale_phase: bool = True) -> list[str]:
    """The phase order: ``prototype``, (``scale``), ``basis_1`` … ``basis_D``."""
    return [
        "prototype",
        *(["scale"] if scale_phase else []),
        *[f"basis_{i + 1}" for i in range(num_basis)],
    ]


def phase_state(phase: str, scale_phase: bool = True) -> tuple[bool, int]:
    """``(scale active, number of active basis vectors)`` during ``phase``.

    Without a separate scale phase the scale is switched on with ``basis_1``.
    """
    if phase == "prototype":
        return False, 0
    if phase == "scale":
        return True, 0
    if phase.startswith("basis_"):
        return True, int(phase.removeprefix("basis_"))
    raise ValueError(f"unknown curriculum phase {phase!r}")


@dataclasses.dataclass
class PhaseRecord:
    """One phase of a curriculum run.

    Attributes:
        phase: The phase name.
        start_epoch: First epoch (0-based) trained in this phase.
        end_epoch: Last epoch trained in it (``None`` while running).
        reason: Why it ended: ``plateau``, ``cap`` or ``None`` (still running / last phase).
        end_loss: Mean training loss of its last epoch.
        best_loss: Best epoch loss seen by the end of the phase.
    """

    phase: str
    start_epoch: int
    end_epoch: int | None = None
    reason: str | None = None
    end_loss: float | None = None
    best_loss: float | None = None


class PlateauCurriculum:
    """Advance through phases on a loss plateau or at a per-phase epoch cap.

    Args:
        phases: Phase names in order.
        tolerance: Relative improvement that counts: a loss L is a new best when
            ``L < (1 − tolerance) · best``.
        patience: Epochs without a new best that make a plateau.
        max_epochs: Per-phase epoch cap (``0`` disables it).
        min_epochs: Epochs a phase lasts at least before a plateau may end it.
    """

    def __init__(
        self,
        phases: list[str],
        tolerance: float = 1e-3,
        patience: int = 10,
        max_epochs: int = 100,
        min_epochs: int = 1,
    ) -> None:
        if not phases:
            raise ValueError("a curriculum needs at least one phase")
        if patience < 1 or tolerance < 0 or max_epochs < 0:
            raise ValueError("patience must be >= 1, tolerance >= 0 and max_epochs >= 0")
        self.phases, self.tolerance, self.patience = list(phases), tolerance, patience
        self.max_epochs, self.min_epochs = max_epochs, min_epochs
        self.index = 0
        self.best = float("inf")
        self.stale = 0
        self.epochs_in_phase = 0
        self.history: list[PhaseRecord] = [PhaseRecord(self.phases[0], 0)]
        self.losses: list[float] = []

    @property
    def phase(self) -> str:
        """The current phase."""
        return self.phases[self.index]

    @property
    def finished(self) -> bool:
        """Whether the last phase is active."""
        return self.index == len(self.phases) - 1

    def update(self, epoch: int, loss: float) -> str | None:
        """Record the mean loss of ``epoch``; return the newly activated phase, if any."""
        self.epochs_in_phase += 1
        self.losses.append(float(loss))
        if loss < (1.0 - self.tolerance) * self.best:
            self.best, self.stale = loss, 0
        else:
            self.stale += 1
        current = self.history[-1]
        current.end_loss, current.best_loss = float(loss), float(self.best)
        if self.finished:
            return None
        reason = None
        if self.stale >= self.patience and self.epochs_in_phase >= self.min_epochs:
            reason = "plateau"
        elif self.max_epochs and self.epochs_in_phase >= self.max_epochs:
            reason = "cap"
        if reason is None:
            return None
        current.end_epoch, current.reason = epoch, reason
        self.index += 1
        self.stale, self.epochs_in_phase = 0, 0
        self.history.append(PhaseRecord(self.phase, epoch + 1))
        return self.phase

    def close(self, epoch: int) -> None:
        """Mark the running phase as ended at ``epoch`` (end of training)."""
        if self.history[-1].end_epoch is None:
            self.history[-1].end_epoch = epoch

    def state_dict(self) -> dict[str, Any]:
        """Resumable state (for checkpoints)."""
        return {
            "index": self.index,
            "best": self.best,
            "stale": self.stale,
            "epochs_in_phase": self.epochs_in_phase,
            "history": [dataclasses.asdict(record) for record in self.history],
            "losses": list(self.losses),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        self.index, self.best, self.stale = state["index"], state["best"], state["stale"]
        self.epochs_in_phase = state["epochs_in_phase"]
        self.history = [PhaseRecord(**record) for record in state["history"]]
        self.losses = list(state.get("losses", []))
