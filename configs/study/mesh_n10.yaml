# Mesh-size sweep: the cube with 10 points per edge, M = 6 n^2 - 12 n + 8 = 488 vertices (the
# network's vertex count follows the mesh).
model:
  init_args:
    n_per_edge: 10
