"""Worker of the real 2-process gloo test of PoseMAP (kept import-light for fast spawning)."""

from __future__ import annotations

import numpy as np


def run(rank, port, keys, images, out):
    import torch.distributed as dist

    from gce.metrics.posemap import PoseMAP

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    try:
        metric = PoseMAP(protocol="housecat6d")
        arrays = []
        # alternate images between the ranks, then give rank 1 nothing (an idle rank)
        for split in (lambda k: k % 2, lambda k: 0):
            metric.reset()
            for k in range(len(keys)):
                if split(k) == rank:
                    metric.update(keys[k], images[k])
            result = metric.compute_result()
            arrays.append(np.concatenate([result.iou_ap.ravel(), result.pose_ap.ravel()]))
        if rank == 0:
            np.save(out, np.stack(arrays))
    finally:
        dist.destroy_process_group()
