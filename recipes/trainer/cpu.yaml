# Trainer preset: one process on the CPU. Use with `extends: trainer/cpu.yaml`.
trainer:
  accelerator: cpu   # run on the CPU even when a GPU is visible
  devices: 1         # one process
  strategy: auto     # no distribution
  precision: 32-true # full float32 (bf16 on CPU is slower than fp32 for these networks)
  threads: 2         # torch threads, fixed (they change float results): demo step at batch 8
                     # 0.44 s with 2, 0.53 s with 1 (docs/benchmarks/demo-threads-cpu-2026-12-23.json)
