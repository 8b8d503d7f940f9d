# Table 3: one view per sequence (the alignment sees a single image; docs/design.md section 12: a shortcut).
data:
  init_args:
    views_per_group: 1
