# Table 3: no PCA initialisation; sequences keep the frame they were reconstructed in.
data:
  init_args:
    pca_alignment: false
