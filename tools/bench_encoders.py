"""Benchmark: point ops, PointNet2MSG and DINOv2 ViT-S/14 on CPU.

Measures, in one run and on one machine:

- the machine's practical matmul limit (float32 GEMM GFLOP/s, best of three sizes);
- FPS, ball query, kNN and 3-NN interpolation of :mod:`gce.geometry.pointops` at batch 8 on 1024
  points against straightforward pure-PyTorch implementations (the Pointnet_Pointnet2_pytorch
  style loop / matmul-distance / sort versions) and, for FPS, the ``fpsample`` package when it
  is installed (``pip install fpsample``; gce does not need it);
- PointNet2MSG (AG-Pose sizes) forward (eval, inference mode) and forward+backward (train) at
  batch 1 and 8 on 1024 points, for both MLP layouts, with FLOPs per object from
  ``FlopCounterMode``, achieved GFLOP/s, and the FLOP-limited time at the measured matmul rate;
  plus the time of the network's point ops alone (what the FLOP limit does not cover);
- DINOv2 ViT-S/14 at 224x224 (random weights unless ``GCE_DINOV2_WEIGHTS`` is set).

Writes ``docs/benchmarks/encoders-cpu-<YYYY-MM-DD>.json`` and prints rich tables. Each time is
the median of ``--repeat`` runs after 2 warm-ups.

Usage::

    python tools/bench_encoders.py [--repeat 5] [--out docs/benchmarks] [--sections pointnet2]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from rich.console import Console
from rich.table import Table
from torch import Tensor
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from gce.bench.machine import cpu_name
from gce.geometry import pointops
from gce.models.encoders.pointnet2 import PointNet2MSG

console = Console(width=170)


def timed(fn: Callable[[], Any], repeat: int, warmup: int = 2) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return {
        "median_ms": 1e3 * statistics.median(times),
        "min_ms": 1e3 * min(times),
        "max_ms": 1e3 * max(times),
    }


# ---------------------------------------------------------------- straightforward versions


def naive_fps(xyz: Tensor, npoint: int) -> Tensor:
    """Pointnet_Pointnet2_pytorch's loop (start index 0 instead of random)."""
    b, n, _ = xyz.shape
    centroids = torch.zeros(b, npoint, dtype=torch.long)
    distance = torch.ones(b, n) * 1e10
    farthest = torch.zeros(b, dtype=torch.long)
    batch = torch.arange(b)
    for i in range(npoint):
        centroids[:, i] = farthest
        centroid = xyz[batch, farthest, :].view(b, 1, 3)
        dist = torch.sum((xyz - centroid) ** 2, -1)
        mask = dist < distance
        distance[mask] = dist[mask]
        farthest = torch.max(distance, -1)[1]
    return centroids


def naive_sq_dist(src: Tensor, dst: Tensor) -> Tensor:
    dist = -2 * torch.matmul(src, dst.transpose(1, 2))
    dist += src.square().sum(-1, keepdim=True)
    dist += dst.square().sum(-1).unsqueeze(1)
    return dist


def naive_ball_query(radius: float, nsample: int, xyz: Tensor, new_xyz: Tensor) -> Tensor:
    """Pointnet_Pointnet2_pytorch's ``query_ball_point`` with the kernel's strict ``<``."""
    b, n, _ = xyz.shape
    s = new_xyz.shape[1]
    group_idx = torch.arange(n).view(1, 1, n).repeat(b, s, 1)
    group_idx[naive_sq_dist(new_xyz, xyz) >= radius**2] = n
    group_idx = group_idx.sort(dim=-1)[0][:, :, :nsample]
    first = group_idx[:, :, :1].expand(-1, -1, nsample)
    mask = group_idx == n
    group_idx[mask] = first[mask]
    return group_idx


def naive_knn_sort(query: Tensor, reference: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Exact-tie-order kNN the obvious way: full stable sort of the distance rows."""
    d, idx = torch.sort(naive_sq_dist(query, reference), dim=-1, stable=True)
    return d[..., :k].clamp_min(0).sqrt(), idx[..., :k]


def naive_knn_topk(query: Tensor, reference: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """``cdist`` + ``topk``: fast, but tie order unspecified."""
    return torch.cdist(query, reference).topk(k, dim=-1, largest=False)


def naive_interpolate(unknown: Tensor, known: Tensor, feats: Tensor) -> Tensor:
    """AG-Pose stand-in style: stable sort for 3-NN, advanced indexing, weighted sum."""
    dist, idx = naive_knn_sort(unknown, known, 3)
    recip = 1.0 / (dist + 1e-8)
    weight = recip / recip.sum(-1, keepdim=True)
    batch = torch.arange(feats.shape[0]).view(-1, 1, 1)
    return (feats[batch, idx] * weight.unsqueeze(-1)).sum(2)


def fpsample_fps(xyz: Tensor, npoint: int) -> Tensor:
    import fpsample  # optional

    points = xyz.numpy()
    return torch.stack(
        [
            torch.from_numpy(fpsample.fps_sampling(p, npoint, start_idx=0).astype("int64"))
            for p in points
        ]
    )


# ----------------------------------------------------------------------------- sections


def bench_matmul(repeat: int) -> dict[str, Any]:
    """float32 GEMM rate at a large, a ViT-like and a PointNet-like size (best run each)."""
    sizes = {
        "2048^3": (2048, 2048, 2048),
        "2056x384x1536": (2056, 384, 1536),
        "32768x256x256": (32768, 256, 256),
    }
    out: dict[str, Any] = {}
    for name, (m, k, n) in sizes.items():
        a, b = torch.randn(m, k), torch.randn(k, n)
        t = timed(lambda a=a, b=b: a @ b, max(repeat, 5))
        out[name] = {
            **t,
            "gflops_best_run": 2 * m * k * n / (t["min_ms"] * 1e6),
            "gflops_median": 2 * m * k * n / (t["median_ms"] * 1e6),
        }
    out["practical_gflops"] = max(v["gflops_best_run"] for v in out.values())
    return out


def object_clouds(batch: int, n: int = 1024, seed: int = 0) -> Tensor:
    """Centred noisy ellipsoid shells a few cm to 15 cm across (object-like, metric)."""
    g = torch.Generator().manual_seed(seed)
    direction = F.normalize(torch.randn(batch, n, 3, generator=g), dim=-1)
    axes = 0.04 + 0.11 * torch.rand(batch, 1, 3, generator=g)
    xyz = direction * axes + 0.002 * torch.randn(batch, n, 3, generator=g)
    return xyz - xyz.mean(1, keepdim=True)


def bench_point_ops(repeat: int) -> list[dict[str, Any]]:
    xyz = object_clouds(8)
    rows = []

    def row(
        op: str,
        shape: str,
        ours: Callable,
        base: Callable,
        base_name: str,
        same: bool,
        target: bool = True,
    ):
        t_ours, t_base = timed(ours, repeat), timed(base, repeat)
        rows.append(
            {
                "op": op,
                "shape": shape,
                "gce": t_ours,
                "baseline": base_name,
                "baseline_time": t_base,
                "speedup": t_base["median_ms"] / t_ours["median_ms"],
                "best_run_speedup": t_base["min_ms"] / t_ours["min_ms"],
                "same_result": same,
                "counts_for_3x_target": target,
            }
        )

    ours_idx = pointops.farthest_point_sample(xyz, 512)
    row(
        "fps",
        "B8 1024->512",
        lambda: pointops.farthest_point_sample(xyz, 512),
        lambda: naive_fps(xyz, 512),
        "python-loop (Pointnet_Pointnet2_pytorch)",
        bool(torch.equal(ours_idx, naive_fps(xyz, 512))),
    )
    try:
        same = bool(torch.equal(ours_idx, fpsample_fps(xyz, 512)))
        row(
            "fps",
            "B8 1024->512",
            lambda: pointops.farthest_point_sample(xyz, 512),
            lambda: fpsample_fps(xyz, 512),
            "fpsample.fps_sampling (C++, loop over batch)",
            same,
            target=False,
        )
    except ImportError:
        rows.append({"op": "fps", "baseline": "fpsample", "skipped": "fpsample not installed"})
    row(
        "fps + distance table",
        "B8 1024->512",
        lambda: pointops.farthest_point_sample_with_sq_dist(xyz, 512),
        lambda: naive_fps(xyz, 512),
        "python-loop FPS (no table)",
        True,
        target=False,
    )

    centres = pointops.group_points(xyz, ours_idx)
    for radius, nsample in ((0.01, 16), (0.02, 32), (0.04, 32)):
        ours = pointops.ball_query(radius, nsample, xyz, centres)
        same = bool(torch.equal(ours, naive_ball_query(radius, nsample, xyz, centres)))
        row(
            "ball_query",
            f"B8 512x1024 r={radius} k={nsample}",
            lambda r=radius, k=nsample: pointops.ball_query(r, k, xyz, centres),
            lambda r=radius, k=nsample: naive_ball_query(r, k, xyz, centres),
            "matmul distance + mask + sort",
            same,
        )
    _, table = pointops.farthest_point_sample_with_sq_dist(xyz, 512)
    row(
        "ball_query (from FPS table)",
        "B8 512x1024 r=0.02 k=32",
        lambda: pointops.ball_query_from_sq_dist(0.02, 32, table),
        lambda: naive_ball_query(0.02, 32, xyz, centres),
        "matmul distance + mask + sort",
        True,
        target=False,
    )

    for k in (3, 16):
        ours = pointops.knn(xyz, xyz, k)[1]
        row(
            "knn",
            f"B8 1024x1024 k={k}",
            lambda k=k: pointops.knn(xyz, xyz, k),
            lambda k=k: naive_knn_sort(xyz, xyz, k),
            "matmul distance + stable sort",
            bool(torch.equal(ours, naive_knn_sort(xyz, xyz, k)[1])),
        )
        row(
            "knn",
            f"B8 1024x1024 k={k}",
            lambda k=k: pointops.knn(xyz, xyz, k),
            lambda k=k: naive_knn_topk(xyz, xyz, k),
            "cdist + topk (ties unspecified)",
            bool(torch.equal(ours, naive_knn_topk(xyz, xyz, k)[1])),
            target=False,
        )

    feats = torch.randn(8, 512, 128)
    ours = pointops.three_nn_interpolate(xyz, centres, feats)
    row(
        "three_nn_interpolate",
        "B8 512->1024 C=128",
        lambda: pointops.three_nn_interpolate(xyz, centres, feats),
        lambda: naive_interpolate(xyz, centres, feats),
        "stable sort + indexing (AG-Pose stand-in)",
        bool(torch.allclose(ours, naive_interpolate(xyz, centres, feats), atol=1e-5)),
    )
    return rows


def count_flops(fn: Callable[[], Any]) -> int:
    def cpu_flash(query, key, value, *args, out_shape=None, **kwargs):
        return sdpa_flop_count(query, key, value)

    mapping = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: cpu_flash}
    with FlopCounterMode(display=False, custom_mapping=mapping) as counter:
        fn()
    return counter.get_total_flops()


def network_point_ops(model: PointNet2MSG, xyz: Tensor) -> None:
    """The point ops PointNet2MSG runs, without its MLPs (FPS, gathers, ball queries, 3-NN)."""
    levels, tables = [xyz], []
    for sa in model.SA_modules:
        idx, table = pointops.farthest_point_sample_with_table(
            levels[-1], sa.npoint, tie_rule=sa.fps_tie_rule
        )
        for radius, nsample in zip(sa.radii, sa.nsamples, strict=True):
            pointops.ball_query_from_sq_dist(radius, nsample, table)
        levels.append(pointops.group_points(levels[-1], idx))
        tables.append(table)
    for level, table in enumerate(tables):
        pointops.three_nn(levels[level], levels[level + 1], table)


def bench_pointnet2(repeat: int, gflops: float) -> dict[str, Any]:
    """Both layouts; FLOP limits from this layout's FLOPs and from AG-Pose's (conv2d) FLOPs."""
    rows = []
    agpose_flops: dict[tuple[int, str], int] = {}
    for layout in ("conv2d", "channels_last"):
        torch.manual_seed(0)
        model = PointNet2MSG(PointNet2MSG.Config(layout=layout))
        for batch in (1, 8):
            xyz = object_clouds(batch)

            def forward(model=model, xyz=xyz) -> None:
                model.eval()
                with torch.inference_mode():
                    model(xyz)

            def train_step(model=model, xyz=xyz) -> None:
                model.train()
                model.zero_grad(set_to_none=True)
                model(xyz).square().mean().backward()

            for mode, fn in (("forward (eval)", forward), ("forward+backward (train)", train_step)):
                flops = count_flops(fn)
                agpose_flops.setdefault((batch, mode), flops)
                t = timed(fn, repeat)
                limit_ms = flops / (gflops * 1e6)
                agpose_limit_ms = agpose_flops[(batch, mode)] / (gflops * 1e6)
                rows.append(
                    {
                        "layout": layout,
                        "batch": batch,
                        "mode": mode,
                        **t,
                        "ms_per_object": t["median_ms"] / batch,
                        "gflop_per_object": flops / batch / 1e9,
                        "achieved_gflops": flops / (t["median_ms"] * 1e6),
                        "flop_limited_ms": limit_ms,
                        "ratio_to_flop_limited": t["median_ms"] / limit_ms,
                        "ratio_to_flop_limited_best_run": t["min_ms"] / limit_ms,
                        "agpose_gflop_per_object": agpose_flops[(batch, mode)] / batch / 1e9,
                        "agpose_flop_limited_ms": agpose_limit_ms,
                        "ratio_to_agpose_flop_limited": t["median_ms"] / agpose_limit_ms,
                    }
                )
    model = PointNet2MSG(PointNet2MSG.Config())
    breakdown = {}
    for batch in (1, 8):
        xyz = object_clouds(batch)
        clouds = [
            (object_clouds(batch, n), s)
            for n, s in ((1024, 512), (512, 256), (256, 128), (128, 64))
        ]
        breakdown[f"batch_{batch}"] = {
            "point_ops": timed(lambda xyz=xyz: network_point_ops(model, xyz), repeat),
            "fps_only": timed(
                lambda clouds=clouds: [pointops.farthest_point_sample(c, s) for c, s in clouds],
                repeat,
            ),
        }
    return {"runs": rows, "point_op_time": breakdown}


def bench_dinov2(repeat: int) -> dict[str, Any]:
    try:
        from gce.models.encoders.dinov2 import build_dinov2
    except ImportError as error:
        return {"skipped": f"gce.models.encoders.dinov2 not importable: {error}"}
    encoder = build_dinov2("vits14", allow_random_init=True).eval()
    runs = []
    for batch in (1, 8):
        images = torch.randn(batch, 3, 224, 224)

        def forward(images=images) -> None:
            with torch.inference_mode():
                encoder(images, token_type="prenorm")

        flops = count_flops(forward)
        t = timed(forward, repeat)
        runs.append(
            {
                "batch": batch,
                **t,
                "ms_per_image": t["median_ms"] / batch,
                "gflop_per_image": flops / batch / 1e9,
                "achieved_gflops": flops / (t["median_ms"] * 1e6),
            }
        )
    return {
        "model": "dinov2_vits14 at 224x224, token_type prenorm",
        "pretrained": bool(encoder.pretrained),
        "runs": runs,
    }


# ------------------------------------------------------------------------------- report


def print_report(result: dict[str, Any]) -> None:
    mm = result["matmul"]
    sizes = ", ".join(
        f"{k} {v['gflops_best_run']:.1f}" for k, v in mm.items() if isinstance(v, dict)
    )
    console.print(f"[bold]matmul[/]: practical {mm['practical_gflops']:.1f} GFLOP/s ({sizes})")
    table = Table(title="point ops (median ms)")
    for col in (
        "op",
        "shape",
        "gce",
        "baseline",
        "baseline ms",
        "speedup",
        "best-run speedup",
        "same",
    ):
        table.add_column(col)
    for r in result["point_ops"]:
        if "skipped" in r:
            table.add_row(r["op"], "", "", r["baseline"], r["skipped"], "", "", "")
            continue
        table.add_row(
            r["op"],
            r["shape"],
            f"{r['gce']['median_ms']:.1f}",
            r["baseline"],
            f"{r['baseline_time']['median_ms']:.1f}",
            f"{r['speedup']:.1f}x",
            f"{r['best_run_speedup']:.1f}x",
            str(r["same_result"]),
        )
    console.print(table)
    table = Table(title="PointNet2MSG, 1024 points")
    for col in (
        "layout",
        "batch",
        "mode",
        "median ms",
        "best ms",
        "ms/object",
        "GFLOP/object",
        "GFLOP/s",
        "FLOP-limited ms",
        "ratio",
        "best-run ratio",
        "vs AG-Pose FLOPs",
    ):
        table.add_column(col)
    for r in result["pointnet2"]["runs"]:
        table.add_row(
            r["layout"],
            str(r["batch"]),
            r["mode"],
            f"{r['median_ms']:.1f}",
            f"{r['min_ms']:.1f}",
            f"{r['ms_per_object']:.1f}",
            f"{r['gflop_per_object']:.3f}",
            f"{r['achieved_gflops']:.1f}",
            f"{r['flop_limited_ms']:.1f}",
            f"{r['ratio_to_flop_limited']:.2f}x",
            f"{r['ratio_to_flop_limited_best_run']:.2f}x",
            f"{r['ratio_to_agpose_flop_limited']:.2f}x",
        )
    console.print(table)
    for key, value in result["pointnet2"]["point_op_time"].items():
        console.print(
            f"PointNet2MSG point ops alone, {key}: {value['point_ops']['median_ms']:.1f} ms"
            f" (FPS chain {value['fps_only']['median_ms']:.1f} ms)"
        )
    dino = result["dinov2"]
    if "skipped" in dino:
        console.print(f"[yellow]DINOv2 section skipped[/]: {dino['skipped']}")
    else:
        for r in dino["runs"]:
            console.print(
                f"DINOv2 ViT-S/14 224 batch {r['batch']}: {r['median_ms']:.1f} ms "
                f"({r['ms_per_image']:.1f} ms/image, {r['gflop_per_image']:.2f} GFLOP, "
                f"{r['achieved_gflops']:.1f} GFLOP/s, pretrained={dino['pretrained']})"
            )


SECTIONS = ("point_ops", "pointnet2", "dinov2")


def section_meta(start_load: tuple[float, float, float]) -> dict[str, Any]:
    return {
        "measured_at": datetime.datetime.now().isoformat(timespec="seconds"),
        "load_average_at_start": start_load,
        "load_average_at_end": os.getloadavg(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--out", default="docs/benchmarks")
    parser.add_argument(
        "--sections",
        default=",".join(SECTIONS),
        help="comma-separated subset of point_ops,pointnet2,dinov2; the others are kept from "
        "today's JSON if it exists (re-measure a section a load spike spoiled)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=0,
        help="torch intra-op threads (0: torch's default). On a shared machine 1 thread avoids "
        "OpenMP barrier stalls when another process holds a core",
    )
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    sections = [name.strip() for name in args.sections.split(",") if name.strip()]
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        parser.error(f"unknown sections {unknown}; choose from {', '.join(SECTIONS)}")

    date = datetime.date.today().isoformat()
    path = Path(args.out) / f"encoders-cpu-{date}.json"
    result: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    result.update(
        {
            "benchmark": "encoders",
            "date": date,
            "machine": {
                "cpu": cpu_name(),
                "logical_cpus": os.cpu_count(),
                "torch": torch.__version__,
                "torch_threads": torch.get_num_threads(),
                "python": platform.python_version(),
            },
            "method": f"median of {args.repeat} runs after 2 warm-ups (min_ms: best run); "
            "FLOPs from FlopCounterMode (2 x MAC of mm/addmm/bmm/conv/SDPA); FLOP-limited "
            "time = FLOPs / the practical matmul GFLOP/s (best run of the fastest of three "
            "GEMM sizes) measured in the same run as the PointNet2MSG timings",
            "notes": [
                "same_result compares indices (values for interpolation) with the baseline; "
                "baselines that expand |a|^2 + |b|^2 - 2ab round differently, so near-ties may "
                "swap and a point's distance to itself is not exactly 0 (which changes 3-NN "
                "interpolation weights for points that are also known points).",
                "The machine is shared by several engineers (2 cores); each section records "
                "its load averages, and min_ms is the least-disturbed run.",
                "PointNet2MSG channels_last does fewer FLOPs than AG-Pose's conv2d arrangement "
                "(first layers applied before grouping / interpolation); "
                "ratio_to_agpose_flop_limited uses the AG-Pose FLOP count.",
            ],
        }
    )
    if "point_ops" in sections:
        start = os.getloadavg()
        result["point_ops"] = bench_point_ops(args.repeat)
        result["point_ops_meta"] = section_meta(start)
    if "pointnet2" in sections:
        start = os.getloadavg()
        result["matmul"] = bench_matmul(args.repeat)
        result["pointnet2"] = bench_pointnet2(args.repeat, result["matmul"]["practical_gflops"])
        result["pointnet2_meta"] = section_meta(start)
    if "dinov2" in sections:
        start = os.getloadavg()
        result["dinov2"] = bench_dinov2(args.repeat)
        result["dinov2_meta"] = section_meta(start)
    missing = [name for name in (*SECTIONS, "matmul") if name not in result]
    if missing:
        parser.error(f"no measurement yet for {missing}: run those sections")
    b8 = [
        r for r in result["pointnet2"]["runs"] if r["batch"] == 8 and r["layout"] == "channels_last"
    ]
    target_ops = [r for r in result["point_ops"] if r.get("counts_for_3x_target")]
    point_op_time = result["pointnet2"]["point_op_time"]["batch_8"]
    result["targets"] = {
        "point_ops_min_speedup_vs_straightforward": min(r["speedup"] for r in target_ops),
        "point_ops_min_best_run_speedup_vs_straightforward": min(
            r["best_run_speedup"] for r in target_ops
        ),
        "pointnet2_b8_ratio_to_flop_limited": {r["mode"]: r["ratio_to_flop_limited"] for r in b8},
        "pointnet2_b8_ratio_to_flop_limited_best_run": {
            r["mode"]: r["ratio_to_flop_limited_best_run"] for r in b8
        },
        "pointnet2_b8_ratio_to_agpose_flop_limited": {
            r["mode"]: r["ratio_to_agpose_flop_limited"] for r in b8
        },
        "pointnet2_b8_point_ops_alone_ms": point_op_time["point_ops"]["median_ms"],
        "pointnet2_b8_fps_chain_ms": point_op_time["fps_only"]["median_ms"],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1) + "\n")
    print_report(result)
    console.print(f"wrote {path}")


if __name__ == "__main__":
    main()
