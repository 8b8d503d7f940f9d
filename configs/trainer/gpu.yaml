# One GPU, bf16 mixed precision (alignment and rasterization stay fp32 inside the module).
trainer:
  accelerator: gpu
  strategy: auto
  devices: 1
  num_nodes: 1
  precision: bf16-mixed
