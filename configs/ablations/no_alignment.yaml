# Table 3: no per-sequence alignment; labels come from the PCA frame as is.
model:
  init_args:
    aligner:
      init_args:
        strategy: none
