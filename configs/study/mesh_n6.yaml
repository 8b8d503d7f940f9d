# Mesh-size sweep: the cube with 6 points per edge, M = 6 n^2 - 12 n + 8 = 152 vertices.
model:
  init_args:
    n_per_edge: 6
    net:
      init_args:
        num_vertices: 152
