# Table 3: two views per sequence for the joint alignment.
data:
  init_args:
    views_per_group: 2
