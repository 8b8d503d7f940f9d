# Several nodes of 4 GPUs, DDP: one process per GPU, started by srun or torchrun; Lightning reads
# the cluster environment (SLURMEnvironment or TorchElasticEnvironment) for ranks and the
# rendezvous host. NUM_NODES must be the node count of the launch (Lightning refuses another);
# it defaults to 2.
#   sbatch --nodes=4 scripts/slurm_train.sh      # exports NUM_NODES from the allocation
#   NUM_NODES=2 torchrun --nnodes 2 --nproc-per-node 4 --rdzv-backend c10d \
#     --rdzv-endpoint node01:29500 --rdzv-id canon-paper \
#     train.py fit --config configs/paper.yaml --config configs/trainer/multinode.yaml
#                                                 # the same line on every node
trainer:
  accelerator: gpu
  strategy: ddp
  devices: 4
  num_nodes: ${oc.env:NUM_NODES,2}
  precision: bf16-mixed
