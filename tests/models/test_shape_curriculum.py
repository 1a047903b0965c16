import pytest

from gce.models.shape_curriculum import PlateauCurriculum, phase_names, phase_state


def test_phase_order_and_states():
    assert phase_names(2) == ["prototype", "scale", "basis_1", "basis_2"]
    assert phase_names(1, scale_phase=False) == ["prototype", "basis_1"]
    assert phase_state("prototype") == (False, 0)
    assert phase_state("scale") == (True, 0)
    assert phase_state("basis_2") == (True, 2)


def _run(curriculum, losses):
    events = {}
    for epoch, loss in enumerate(losses):
        new = curriculum.update(epoch, loss)
        if new:
            events[epoch] = new
    return events


def test_plateau_activates_after_patience_epochs_without_real_improvement():
    curriculum = PlateauCurriculum(phase_names(1), tolerance=0.01, patience=3, max_epochs=100)
    # epochs 0-2 improve, 3-5 improve by only 0.1 % (below the tolerance): plateau at epoch 5
    losses = [1.0, 0.8, 0.6, 0.5994, 0.5990, 0.5985, 0.3, 0.2, 0.2, 0.2, 0.2, 0.2]
    events = _run(curriculum, losses)
    assert events == {5: "scale", 10: "basis_1"}
    assert [r.reason for r in curriculum.history] == ["plateau", "plateau", None]
    assert curriculum.history[1].start_epoch == 6 and curriculum.history[1].end_epoch == 10
    assert curriculum.finished


def test_cap_activates_when_the_loss_keeps_creeping_down():
    curriculum = PlateauCurriculum(phase_names(2), tolerance=1e-3, patience=10, max_epochs=4)
    losses = [1.0 * 0.9**e for e in range(20)]
    events = _run(curriculum, losses)
    assert events == {3: "scale", 7: "basis_1", 11: "basis_2"}
    assert {r.reason for r in curriculum.history[:-1]} == {"cap"}


def test_state_round_trip():
    curriculum = PlateauCurriculum(phase_names(1), tolerance=0.0, patience=2, max_epochs=0)
    _run(curriculum, [1.0, 1.0, 1.0])
    clone = PlateauCurriculum(phase_names(1))
    clone.load_state_dict(curriculum.state_dict())
    assert clone.phase == curriculum.phase == "scale"
    assert clone.history == curriculum.history


def test_bad_settings_rejected():
    with pytest.raises(ValueError):
        PlateauCurriculum([])
    with pytest.raises(ValueError):
        PlateauCurriculum(["prototype"], patience=0)
