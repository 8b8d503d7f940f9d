# Mesh-size sweep: the cube with 6 points per edge, M = 6 n^2 - 12 n + 8 = 152 vertices (the
# network's vertex count follows the mesh).
# This is configs/study.yaml's own mesh (from configs/base.yaml): the sweep reuses the "full"
# row for it.
model:
  init_args:
    n_per_edge: 6
