# Table 3: a sphere instead of the cube as the canonical mesh, same vertex count.
model:
  init_args:
    mesh: sphere                     # M: the cube's for n_per_edge; the network follows it
