# Per-category control (Ours^cat, docs/study.md): a model trained on chair alone, the same step
# budget; compared with the category-agnostic full row on chair's held-out instances.
data:
  init_args:
    train_categories: [chair]
