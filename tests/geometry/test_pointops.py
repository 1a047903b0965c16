"""Point ops against simple loops transcribing the pointnet2 kernels.

The loops follow AG-Pose ``model/pointnet2/_ext_src/src/{sampling,ball_query,interpolate}_gpu.cu``;
:func:`ref_fps_kernel` transcribes ``furthest_point_sampling_kernel`` thread by thread, with its
block size (``opt_n_threads`` of ``cuda_utils.h``) and its shared-memory tree reduction.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gce.geometry import pointops as P

F32 = np.float32


def _sq(a: np.ndarray, b: np.ndarray) -> np.float32:
    """The kernels' float32 formula ``(dx*dx + dy*dy) + dz*dz``."""
    dx, dy, dz = F32(a[0]) - F32(b[0]), F32(a[1]) - F32(b[1]), F32(a[2]) - F32(b[2])
    return F32(F32(F32(dx * dx) + F32(dy * dy)) + F32(dz * dz))


def ref_fps(points: np.ndarray, npoint: int, start: int = 0, exclude: bool = False) -> list[int]:
    n = len(points)
    temp = [F32(1e10)] * n
    old, picks = start, [start]
    for _ in range(1, npoint):
        best, besti = -1.0, 0
        for k in range(n):
            x = points[k]
            mag = F32(F32(F32(x[0] * x[0]) + F32(x[1] * x[1])) + F32(x[2] * x[2]))
            if exclude and float(mag) <= 1e-3:
                continue
            d2 = min(_sq(x, points[old]), temp[k])
            temp[k] = d2
            if d2 > best:
                best, besti = d2, k
        old = besti
        picks.append(old)
    return picks


def ref_opt_n_threads(work_size: int) -> int:
    """``opt_n_threads`` of ``cuda_utils.h``: the power of two from a double-precision log."""
    pow_2 = int(math.log(float(work_size)) / math.log(2.0))
    return max(min(1 << pow_2, 512), 1)


def ref_fps_kernel(points: np.ndarray, npoint: int, exclude: bool = False) -> list[int]:
    """``furthest_point_sampling_kernel``: every thread's strided scan, then the tree reduction."""
    n = len(points)
    block = ref_opt_n_threads(n)
    temp = [F32(1e10)] * n
    mag = [F32(F32(F32(x[0] * x[0]) + F32(x[1] * x[1])) + F32(x[2] * x[2])) for x in points]
    old, picks = 0, [0]
    for _ in range(1, npoint):
        dists, dists_i = [], []
        for tid in range(block):
            best, besti = F32(-1), 0
            for k in range(tid, n, block):
                if exclude and float(mag[k]) <= 1e-3:
                    continue
                d2 = min(_sq(points[k], points[old]), temp[k])
                temp[k] = d2
                besti = k if d2 > best else besti
                best = d2 if d2 > best else best
            dists.append(best)
            dists_i.append(besti)
        stride = block // 2
        while stride >= 1:
            for tid in range(stride):  # __update(dists, dists_i, tid, tid + stride)
                v1, v2 = dists[tid], dists[tid + stride]
                i1, i2 = dists_i[tid], dists_i[tid + stride]
                dists[tid] = max(v1, v2)
                dists_i[tid] = i2 if v2 > v1 else i1
            stride //= 2
        old = dists_i[0]
        picks.append(old)
    return picks


def ref_ball_query(points: np.ndarray, centres: np.ndarray, radius: float, nsample: int):
    r2 = F32(F32(radius) * F32(radius))
    out = []
    for c in centres:
        idx, cnt = [0] * nsample, 0
        for k in range(len(points)):
            if cnt == nsample:
                break
            if _sq(c, points[k]) < r2:
                if cnt == 0:
                    idx = [k] * nsample
                idx[cnt] = k
                cnt += 1
        out.append(idx)
    return out


def ref_three_nn(unknown: np.ndarray, known: np.ndarray):
    dists, idxs = [], []
    for u in unknown:
        best = [math.inf] * 3
        besti = [0] * 3
        for k in range(len(known)):
            d = float(_sq(u, known[k]))
            if d < best[0]:
                best, besti = [d, best[0], best[1]], [k, besti[0], besti[1]]
            elif d < best[1]:
                best, besti = [best[0], d, best[1]], [besti[0], k, besti[1]]
            elif d < best[2]:
                best[2], besti[2] = d, k
        dists.append(best)
        idxs.append(besti)
    return np.sqrt(np.array(dists, dtype=np.float32)), np.array(idxs)


def ref_knn(query: np.ndarray, reference: np.ndarray, k: int):
    idx = [
        sorted(range(len(reference)), key=lambda j, q=q: (float(_sq(q, reference[j])), j))[:k]
        for q in query
    ]
    return np.array(idx)


def _cloud(batch: int, n: int, seed: int, scale: float = 0.1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, n, 3, generator=g) * scale


@pytest.mark.parametrize("start", [0, 7])
def test_fps_matches_kernel_loop(start: int) -> None:
    xyz = _cloud(2, 90, seed=1)
    idx = P.farthest_point_sample(xyz, 25, start_index=start)
    assert idx.dtype == torch.int64 and idx.shape == (2, 25)
    for b in range(2):
        assert idx[b].tolist() == ref_fps(xyz[b].numpy(), 25, start)


def test_fps_sq_dist_table_is_the_pairwise_table() -> None:
    xyz = _cloud(2, 70, seed=2)
    idx, table = P.farthest_point_sample_with_sq_dist(xyz, 20)
    assert torch.equal(idx, P.farthest_point_sample(xyz, 20))
    assert torch.equal(table, P.pairwise_sq_dist(P.group_points(xyz, idx), xyz))


def test_pairwise_sq_dist_is_the_kernel_formula_across_row_blocks() -> None:
    a, b = _cloud(1, 37, seed=14), _cloud(1, 5000, seed=15)  # several row blocks
    diff = a.unsqueeze(2) - b.unsqueeze(1)
    sq = diff * diff
    expected = (sq[..., 0] + sq[..., 1]) + sq[..., 2]
    assert torch.equal(P.pairwise_sq_dist(a, b), expected)


def test_fps_near_origin_exclusion_is_opt_in() -> None:
    # A centred cloud with many points within 3.16 cm of the origin.
    xyz = _cloud(1, 80, seed=3, scale=0.03)
    near = (xyz[0].square().sum(-1) <= 1e-3).nonzero().flatten().tolist()
    assert len(near) > 20
    every = P.farthest_point_sample(xyz, 80)
    assert sorted(every[0].tolist()) == list(range(80))  # default: a permutation
    faithful = P.farthest_point_sample(xyz, 30, exclude_near_origin=True)
    assert faithful[0].tolist() == ref_fps(xyz[0].numpy(), 30, exclude=True)
    assert not set(faithful[0, 1:].tolist()) & set(near)


def test_fps_all_points_excluded_gives_index_zero() -> None:
    xyz = _cloud(1, 10, seed=4, scale=0.001)
    assert P.farthest_point_sample(xyz, 5, exclude_near_origin=True).tolist() == [[0] * 5]


def test_fps_duplicate_points_tie_rules() -> None:
    xyz = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [1, 0, 0], [0, 1, 0]]])
    # 4 points, 4 threads: slots 1 and 2 tie; bit-reversed 1 -> 2, 2 -> 1, so point 2 wins.
    assert P.farthest_point_sample(xyz, 3).tolist() == [[0, 2, 3]]
    assert P.farthest_point_sample(xyz, 3, tie_rule="lowest_index").tolist() == [[0, 1, 3]]


def _hand_worked_cloud() -> torch.Tensor:
    """12 points: 0, 1 and 4 on the unit axes, the others within 3 cm of the origin."""
    g = torch.Generator().manual_seed(20)
    xyz = (torch.rand(1, 12, 3, generator=g) - 0.5) * 0.03
    xyz[0, 0], xyz[0, 1], xyz[0, 4] = torch.eye(3)
    return xyz


def test_fps_hand_worked_tie_case() -> None:
    # N = 12 runs 8 threads. After point 0, points 1 and 4 tie (d² = 2); slot 4 bit-reversed is
    # 001 and slot 1 is 100, so the kernel takes 4, then 1, then (all eligible points at 0) 0.
    xyz = _hand_worked_cloud()
    assert ref_fps_kernel(xyz[0].numpy(), 4, exclude=True) == [0, 4, 1, 0]
    assert P.farthest_point_sample(xyz, 4, exclude_near_origin=True).tolist() == [[0, 4, 1, 0]]
    lowest = P.farthest_point_sample(xyz, 4, exclude_near_origin=True, tie_rule="lowest_index")
    assert lowest.tolist() == [[0, 1, 4, 0]]
    assert ref_fps(xyz[0].numpy(), 4, exclude=True) == [0, 1, 4, 0]


def _small_object(n: int, eligible: int, seed: int) -> torch.Tensor:
    """A centred cloud with only ``eligible`` points beyond the 3.16 cm exclusion radius.

    Point 0 (the start) is near the origin: were it eligible, it would win every tie at
    distance 0 under both rules (slot 0 comes first in both orders).
    """
    g = torch.Generator().manual_seed(seed)
    direction = torch.nn.functional.normalize(torch.randn(1, n, 3, generator=g), dim=-1)
    radius = torch.rand(1, n, 1, generator=g) * 0.03
    far = 1 + torch.randperm(n - 1, generator=g)[:eligible]
    radius[0, far] = 0.04 + torch.rand(eligible, 1, generator=g) * 0.05
    return direction * radius


def _few_distinct(n: int, distinct: int, seed: int) -> torch.Tensor:
    """``n`` points that repeat ``distinct`` locations (padding by repetition)."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(1, distinct, 3, generator=g) * 0.1
    return base[:, torch.randint(0, distinct, (n,), generator=g)]


@pytest.mark.parametrize(
    "n",
    [
        12,  # the hand-worked size, 8 threads
        31,  # just below a power of two (16 threads)
        32,  # equal to a power of two (32 threads)
        33,  # just above (32 threads, one point in a second round)
        100,
        512,  # the thread cap exactly
        700,  # above the cap: 512 threads, some threads scan two points
    ],
)
def test_fps_equals_the_kernel_transcription_on_ties(n: int) -> None:
    npoint = min(n, 24)
    # Small object: the eligible points run out, every later pick is a tie at distance 0.
    small = _small_object(n, eligible=max(2, npoint // 3), seed=n)
    expected = ref_fps_kernel(small[0].numpy(), npoint, exclude=True)
    got = P.farthest_point_sample(small, npoint, exclude_near_origin=True)
    assert got[0].tolist() == expected
    # Fewer distinct points than samples, no exclusion.
    dup = _few_distinct(n, distinct=max(2, npoint // 2), seed=100 + n)
    got_idx, table = P.farthest_point_sample_with_sq_dist(dup, npoint)
    assert got_idx[0].tolist() == ref_fps_kernel(dup[0].numpy(), npoint)
    assert torch.equal(table, P.pairwise_sq_dist(P.group_points(dup, got_idx), dup))
    _, permuted = P.farthest_point_sample_with_table(dup, npoint)
    assert permuted.columns is not None and torch.equal(permuted.dense(), table)


@pytest.mark.parametrize("rule", ["kernel", "lowest_index"])
@pytest.mark.parametrize(("radius", "nsample"), [(0.03, 4), (0.3, 8)])  # sparse, dense path
def test_consumers_read_the_table_in_its_column_order(rule: str, radius: float, nsample: int):
    xyz = _cloud(2, 100, seed=23)
    xyz[:, 60:] = xyz[:, :40]  # duplicates: ties in FPS, ball query and 3-NN
    idx, table = P.farthest_point_sample_with_table(xyz, 30, tie_rule=rule)
    assert (table.columns is None) == (rule == "lowest_index")
    dense = table.dense()
    centres = P.group_points(xyz, idx)
    assert torch.equal(dense, P.pairwise_sq_dist(centres, xyz))
    got = P.ball_query_from_sq_dist(radius, nsample, table)
    assert torch.equal(got, P.ball_query_from_sq_dist(radius, nsample, dense))
    for b in range(2):
        expected = ref_ball_query(xyz[b].numpy(), centres[b].numpy(), radius, nsample)
        assert got[b].tolist() == expected
    dist, nn_idx = P.three_nn(xyz, centres, table)
    dist_ref, idx_ref = P.three_nn(xyz, centres)
    assert torch.equal(nn_idx, idx_ref) and torch.equal(dist, dist_ref)


def test_fps_tie_rules_differ_only_on_ties() -> None:
    xyz = torch.cat([_cloud(1, 700, seed=21), _small_object(700, 8, seed=23)])
    kernel = P.farthest_point_sample(xyz, 20, exclude_near_origin=True)
    lowest = P.farthest_point_sample(xyz, 20, exclude_near_origin=True, tie_rule="lowest_index")
    assert torch.equal(kernel[0], lowest[0])  # distinct distances: no tie, one answer
    assert kernel[1].tolist() == ref_fps_kernel(xyz[1].numpy(), 20, exclude=True)
    assert lowest[1].tolist() == ref_fps(xyz[1].numpy(), 20, exclude=True)
    assert not torch.equal(kernel[1], lowest[1])


def test_fps_kernel_threads_follow_opt_n_threads() -> None:
    assert [P.fps_kernel_threads(n) for n in range(1, 4096)] == [
        ref_opt_n_threads(n) for n in range(1, 4096)
    ]


def test_fps_kernel_order_is_bit_reversed_slot_then_round() -> None:
    # 12 points, 8 threads: slots in bit-reversed order 0, 4, 2, 6, 1, 5, 3, 7; within a slot
    # the first round (k < 8) comes first.
    assert P.fps_kernel_order(12).tolist() == [0, 8, 4, 2, 10, 6, 1, 9, 5, 3, 11, 7]
    assert P.fps_kernel_order(1).tolist() == [0]


@pytest.mark.parametrize(("radius", "nsample"), [(0.05, 8), (0.12, 16), (0.5, 32), (0.02, 4)])
def test_ball_query_matches_kernel_loop(radius: float, nsample: int) -> None:
    # Radii from nearly empty balls (sparse path, padding) to full ones (dense path).
    xyz = _cloud(2, 60, seed=5)
    centres = torch.cat([xyz[:, :10], _cloud(2, 5, seed=6)], dim=1)  # some centres off-cloud
    idx = P.ball_query(radius, nsample, xyz, centres)
    assert idx.dtype == torch.int64 and idx.shape == (2, 15, nsample)
    for b in range(2):
        assert idx[b].tolist() == ref_ball_query(
            xyz[b].numpy(), centres[b].numpy(), radius, nsample
        )


def test_ball_query_is_strict_and_pads_with_first_found() -> None:
    xyz = torch.tensor([[[0.5, 0, 0], [0.1, 0, 0], [0.0, 0, 0], [0.2, 0, 0]]])
    centre = torch.zeros(1, 1, 3)
    # d² = 0.25 equals r² = 0.25 for index 0: excluded (strict <).
    assert P.ball_query(0.5, 5, xyz, centre).tolist() == [[[1, 2, 3, 1, 1]]]
    assert P.ball_query(0.01, 3, xyz + 5.0, centre).tolist() == [[[0, 0, 0]]]  # none found


def test_ball_query_more_samples_than_points() -> None:
    xyz = _cloud(1, 6, seed=7)
    idx = P.ball_query(10.0, 9, xyz, xyz[:, :2])
    assert idx.tolist() == [[[0, 1, 2, 3, 4, 5, 0, 0, 0]] * 2]


def test_group_points_gathers_and_scatters_gradients() -> None:
    g = torch.Generator().manual_seed(8)
    features = torch.randn(2, 7, 3, dtype=torch.float64, generator=g, requires_grad=True)
    idx = torch.randint(0, 7, (2, 4, 5), generator=g)
    out = P.group_points(features, idx)
    assert out.shape == (2, 4, 5, 3)
    for b in range(2):
        for s in range(4):
            for j in range(5):
                assert torch.equal(out[b, s, j], features[b, idx[b, s, j]])
    assert torch.autograd.gradcheck(lambda f: P.group_points(f, idx), (features,))


def test_knn_matches_sorted_loop_with_ties_to_lower_index() -> None:
    reference = _cloud(2, 40, seed=9)
    reference[:, 20:30] = reference[:, 0:10]  # duplicates: exact ties
    query = torch.cat([reference[:, :6], _cloud(2, 6, seed=10)], dim=1)
    dist, idx = P.knn(query, reference, 5)
    for b in range(2):
        assert idx[b].tolist() == ref_knn(query[b].numpy(), reference[b].numpy(), 5).tolist()
    expected = (P.group_points(reference, idx) - query.unsqueeze(2)).norm(dim=-1)
    torch.testing.assert_close(dist, expected)
    assert (dist[..., 1:] >= dist[..., :-1]).all()


def test_smallest_k_along_a_middle_dim() -> None:
    values = torch.tensor([[[3.0, 1.0], [1.0, 1.0], [2.0, 1.0], [1.0, 0.0]]])  # (1, 4, 2)
    best, idx = P.smallest_k(values, 2, dim=1)
    assert idx.tolist() == [[[1, 3], [3, 0]]] and best.tolist() == [[[1.0, 0.0], [1.0, 1.0]]]


def test_three_nn_matches_kernel_loop_and_accepts_the_fps_table() -> None:
    unknown = _cloud(2, 50, seed=11)
    unknown[:, 40:] = unknown[:, :10]
    known_idx, table = P.farthest_point_sample_with_sq_dist(unknown, 12)
    known = P.group_points(unknown, known_idx)
    dist, idx = P.three_nn(unknown, known)
    dist_t, idx_t = P.three_nn(unknown, known, sq_dist=table)
    assert torch.equal(idx, idx_t) and torch.equal(dist, dist_t)
    for b in range(2):
        ref_dist, ref_idx = ref_three_nn(unknown[b].numpy(), known[b].numpy())
        assert idx[b].tolist() == ref_idx.tolist()
        np.testing.assert_allclose(dist[b].numpy(), ref_dist, rtol=1e-6)


def test_three_nn_interpolate_matches_loop_and_differentiates_features_only() -> None:
    g = torch.Generator().manual_seed(12)
    unknown = torch.randn(2, 9, 3, dtype=torch.float64, generator=g, requires_grad=True)
    known = torch.randn(2, 5, 3, dtype=torch.float64, generator=g, requires_grad=True)
    features = torch.randn(2, 5, 4, dtype=torch.float64, generator=g, requires_grad=True)
    out = P.three_nn_interpolate(unknown, known, features)
    dist, idx = ref_three_nn(unknown[0].detach().numpy(), known[0].detach().numpy())
    for i in range(9):
        recip = [1.0 / (float(d) + 1e-8) for d in dist[i]]
        expected = sum(r / sum(recip) * features[0, idx[i, j]] for j, r in enumerate(recip))
        torch.testing.assert_close(out[0, i], expected, rtol=1e-5, atol=1e-6)
    out.sum().backward()
    assert unknown.grad is None and known.grad is None and features.grad is not None
    assert torch.autograd.gradcheck(
        lambda f: P.three_nn_interpolate(unknown.detach(), known.detach(), f), (features,)
    )


def test_float64_inputs_keep_their_dtype() -> None:
    xyz = _cloud(1, 30, seed=13).double()
    _, table = P.farthest_point_sample_with_sq_dist(xyz, 5)
    assert table.dtype == torch.float64
    assert P.knn(xyz, xyz, 2)[0].dtype == torch.float64


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: P.farthest_point_sample(torch.zeros(1, 4, 2), 2), r"\(B, N, 3\)"),
        (lambda: P.farthest_point_sample(torch.zeros(1, 4, 3), 5), "npoint"),
        (lambda: P.farthest_point_sample(torch.zeros(1, 4, 3), 2, start_index=4), "start_index"),
        (lambda: P.ball_query(0.1, 0, torch.zeros(1, 4, 3), torch.zeros(1, 1, 3)), "nsample"),
        (lambda: P.knn(torch.zeros(1, 2, 3), torch.zeros(1, 4, 3), 5), "k must be"),
        (lambda: P.three_nn(torch.zeros(1, 2, 3), torch.zeros(1, 2, 3)), "at least 3"),
        (lambda: P.farthest_point_sample(torch.zeros(1, 4, 3, dtype=torch.long), 2), "floating"),
        (lambda: P.farthest_point_sample(torch.zeros(1, 4, 3), 2, tie_rule="first"), "tie_rule"),
    ],
)
def test_bad_inputs_say_what_is_wrong(call, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()


@pytest.mark.parametrize("keep_table", [False, True])
@pytest.mark.parametrize("cloud", ["random", "grid"])
def test_numpy_fps_loop_is_bitwise_the_torch_loop(keep_table: bool, cloud: str) -> None:
    from gce.geometry.pointops import _FPS_INIT, _fps_steps_numpy, _fps_steps_torch

    generator = torch.Generator().manual_seed(3)
    if cloud == "random":
        xyz = torch.rand(3, 3, 257, generator=generator) - 0.5
    else:  # many equal distances: the first-maximum rule decides
        axis = torch.arange(7, dtype=torch.float32) * 0.01
        xyz = torch.cartesian_prod(axis, axis, axis)[:300].T.contiguous()
        xyz = xyz.expand(2, 3, 300).contiguous()
    runs = []
    for steps in (_fps_steps_numpy, _fps_steps_torch):
        running = torch.full((xyz.shape[0], 1, xyz.shape[2]), _FPS_INIT)
        running[:, :, 5] = -1.0  # an excluded point
        table = torch.empty(xyz.shape[0], 40, xyz.shape[2]) if keep_table else None
        runs.append((steps(xyz, running, 40, 2, table), table))
    assert torch.equal(runs[0][0], runs[1][0])
    if keep_table:
        assert torch.equal(runs[0][1], runs[1][1])
