# Per-category control (Ours^cat, docs/study.md): a model trained on mug alone, the same step
# budget; compared with the category-agnostic full row on mug's held-out instances.
data:
  init_args:
    train_categories: [mug]
