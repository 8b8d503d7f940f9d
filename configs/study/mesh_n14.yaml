# Mesh-size sweep: the cube with 14 points per edge, M = 6 n^2 - 12 n + 8 = 1016 vertices.
model:
  init_args:
    n_per_edge: 14
    net:
      init_args:
        num_vertices: 1016
