# GCE-Pose on NOCS REAL275, trained on AG-Pose's CAMERA25 + REAL275 mix (30 + 10 per batch,
# 4,000 iterations per epoch, 30 epochs) and tested on REAL275 with the shipped Mask R-CNN
# segmentation results, as AG-Pose. Needs the NOCS data in the DPDN/SPD layout under data/nocs
# (docs/datasets.md) and GCE_DINOV2_WEIGHTS.
#   gce fit recipes/real275.yaml
extends: housecat.yaml
description: GCE-Pose, REAL275 (CAMERA25 + REAL275 training mix)
data:
  name: nocs                       # gce.datasets: NOCS (DPDN/SPD-preprocessed layout)
  root: ${oc.env:GCE_NOCS,data/nocs}
  source: camera+real              # AG-Pose's training mix, test on REAL275
  mix: [30, 10]                    # CAMERA and REAL samples per batch
  batch_size: 40                   # = sum of the mix
  batches_per_epoch: 4000          # AG-Pose: 4,000 iterations per epoch
  test_masks: segmentation         # the shipped Mask R-CNN masks, as published numbers
  val_split: null                  # NOCS has no validation split: report the last epoch
evaluation:
  protocol: nocs                   # 6 classes, mug handle visibility, 5/10 deg, 2/5 cm
  iou: legacy                      # the IoU every published REAL275 number uses
pose:
  epochs: 30                       # AG-Pose: 30 epochs on CAMERA + REAL
