# Mesh-size sweep: the cube with 14 points per edge, M = 6 n^2 - 12 n + 8 = 1016 vertices (the
# paper's mesh; the network's vertex count follows the mesh).
model:
  init_args:
    n_per_edge: 14
