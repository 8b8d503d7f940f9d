# Per-category control (Ours^cat, docs/study.md): a model trained on car alone, the same step
# budget; compared with the category-agnostic full row on car's held-out instances.
data:
  init_args:
    train_categories: [car]
