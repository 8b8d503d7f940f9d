# Data-scale row (docs/study.md): the first 5 training categories of the transfer world
# (lightning_canon.data.procedural.WORLDS), the same step budget and held-out categories.
data:
  init_args:
    train_categories: [car, chair, mug, table, airplane]
