# Trainer preset: one GPU. Use with `extends: trainer/gpu.yaml`.
trainer:
  accelerator: gpu   # CUDA device 0 (pick another with CUDA_VISIBLE_DEVICES)
  devices: 1         # one process on one GPU
  strategy: auto     # no distribution
  precision: 32-true # "bf16-mixed" trades exactness for speed on Ampere and newer
  threads: 0         # torch's default threads (one per core)
