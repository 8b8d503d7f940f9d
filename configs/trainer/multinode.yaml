# Several nodes of 4 GPUs, DDP (launch one process per GPU with torchrun/SLURM; Lightning reads
# the cluster environment). NUM_NODES defaults to 2.
trainer:
  accelerator: gpu
  strategy: ddp
  devices: 4
  num_nodes: ${oc.env:NUM_NODES,2}
  precision: bf16-mixed
