# Trainer preset: one process on the CPU. Use with `extends: trainer/cpu.yaml`.
trainer:
  accelerator: cpu   # run on the CPU even when a GPU is visible
  devices: 1         # one process
  strategy: auto     # no distribution
  precision: 32-true # full float32 (bf16 on CPU is slower than fp32 for these networks)
