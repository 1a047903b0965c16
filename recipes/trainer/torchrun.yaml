# Trainer preset: DDP started by torchrun, e.g.
#   torchrun --nnodes 2 --nproc-per-node 4 --rdzv-endpoint HOST:29500 -m gce fit recipes/housecat.yaml
# Lightning detects the torchelastic environment and takes ranks and world size from it.
trainer:
  accelerator: gpu                                        # CUDA devices
  devices: ${oc.decode:${oc.env:LOCAL_WORLD_SIZE,1}}      # processes per node (torchrun sets it)
  num_nodes: ${oc.decode:${oc.env:GCE_NUM_NODES,1}}       # nodes: set GCE_NUM_NODES to --nnodes
  strategy: ddp                                           # processes already started by torchrun
  sync_batchnorm: true                                    # BatchNorm over the global batch
  precision: 32-true                                      # full float32
  threads: 0                                              # torch's default threads (one per core)
