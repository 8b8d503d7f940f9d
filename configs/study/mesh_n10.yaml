# Mesh-size sweep: the cube with 10 points per edge, M = 6 n^2 - 12 n + 8 = 488 vertices.
# This is configs/study.yaml's own size: the sweep reuses the "full" row for it.
model:
  init_args:
    n_per_edge: 10
    net:
      init_args:
        num_vertices: 488
