# Four GPUs on one node, DDP, bf16 mixed precision (the paper's setup).
trainer:
  accelerator: gpu
  strategy: ddp
  devices: 4
  num_nodes: 1
  precision: bf16-mixed
