"""``PoseMAP``: equal to ``gce evaluate`` on the written files, on one or several processes."""

import warnings

import numpy as np
import pytest
import torch

from gce.errors import UserError
from gce.metrics.evaluate import evaluate_path
from gce.metrics.posemap import PoseMAP
from gce.metrics.results_io import EvaluationWarning, write_result
from gce.metrics.synthetic import make_results

KEYS = [f"test_scene{1 + k // 5}/{k % 5:06d}" for k in range(12)]


@pytest.fixture(scope="module")
def results():
    images = make_results(11, "housecat6d", len(KEYS))
    images[3] = {
        k: (torch.from_numpy(v) if isinstance(v, np.ndarray) else v) for k, v in images[3].items()
    }  # tensors are accepted too
    return images


def _as_rank_zero_of_two(metric, other):
    """Make `metric.compute()` sync as if `other` were the second process (simulated gather)."""
    theirs = []
    for attr in metric._reductions:
        state = getattr(other, attr)
        theirs.append(torch.cat(state) if state else torch.tensor([], dtype=torch.float64))
    calls = iter(theirs)

    def gather(tensor, group=None):
        return [tensor, next(calls)]

    metric.dist_sync_fn = gather
    metric.distributed_available_fn = lambda: True


def test_equals_gce_evaluate_on_the_written_files(results, tmp_path):
    metric = PoseMAP(protocol="housecat6d", iou="legacy")
    order = np.random.default_rng(0).permutation(len(KEYS))  # update order does not matter
    for k in order:
        metric.update(KEYS[k], results[k])
        write_result(tmp_path / f"{KEYS[k]}.pkl", results[k])
    values = metric.compute()
    (expected,) = evaluate_path(tmp_path, "housecat6d", iou="legacy", check_ties=False)
    got = metric.last_result
    np.testing.assert_array_equal(got.iou_ap, expected.iou_ap)
    np.testing.assert_array_equal(got.pose_ap, expected.pose_ap)
    assert values["5deg2cm"].item() == expected.metrics()["5deg2cm"]["mean"]
    assert set(values) == set(expected.metric_names(headline=True))


def test_two_shards_synced_equal_one_process(results):
    single = PoseMAP(protocol="housecat6d")
    first, second = PoseMAP(protocol="housecat6d"), PoseMAP(protocol="housecat6d")
    for k, key in enumerate(KEYS):
        single.update(key, results[k])
        (first if k % 2 else second).update(key, results[k])
    _as_rank_zero_of_two(first, second)
    merged = first.compute_result()
    reference = single.compute_result()
    np.testing.assert_array_equal(merged.iou_ap, reference.iou_ap)
    np.testing.assert_array_equal(merged.pose_ap, reference.pose_ap)


def test_padding_duplicates_count_once_and_conflicts_are_errors(results):
    metric = PoseMAP(protocol="housecat6d")
    metric.update(KEYS[:3], results[:3])
    metric.update(KEYS[0], results[0])  # as a DistributedSampler pads
    with pytest.warns(EvaluationWarning, match="seen more than once"):
        assert len(metric.images()) == 3
    metric.update(KEYS[1], results[2])
    with pytest.raises(UserError, match="updated twice with different results"):
        metric.images()


def test_float32_inputs_are_kept_in_float32(results):
    metric = PoseMAP(protocol="housecat6d")
    metric.update(KEYS[0], results[0])
    ((_, image),) = metric.images()
    assert image.pred_RTs.dtype == np.float32
    np.testing.assert_array_equal(image.pred_RTs, results[0]["pred_RTs"])


def test_invalid_update_and_reset():
    metric = PoseMAP(protocol="nocs")
    with pytest.raises(UserError, match="missing key"):
        metric.update("a", {"gt_class_ids": np.zeros(0)})
    metric.update("a", make_results(0, "nocs", 1)[0])
    metric.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(UserError, match="before any update"):
            metric.compute()


def test_real_two_process_gloo_sync_equals_one_process(results, tmp_path):
    import socket

    import torch.multiprocessing as mp
    from metrics_ddp_worker import run

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    images = [
        {k: (v.numpy() if isinstance(v, torch.Tensor) else v) for k, v in r.items()}
        for r in results
    ]
    out = tmp_path / "ap.npy"
    mp.spawn(run, args=(port, KEYS, images, str(out)), nprocs=2, join=True)
    single = PoseMAP(protocol="housecat6d")
    single.update(KEYS, images)
    reference = single.compute_result()
    expected = np.concatenate([reference.iou_ap.ravel(), reference.pose_ap.ravel()])
    got = np.load(out)
    np.testing.assert_array_equal(got[0], expected)
    np.testing.assert_array_equal(got[1], expected)
