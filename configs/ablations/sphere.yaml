# Table 3: a sphere instead of the cube as the canonical mesh, same vertex count.
model:
  init_args:
    mesh: sphere                     # M defaults to the cube's M for n_per_edge
