# Transfer study base (docs/study.md, "Transfer to new categories"): the study's method
# and network on the transfer world (docs/design.md section 11), whose 5 held-out
# categories recombine the parts of its 22 training categories. Rows are this file alone
# ("full", all 22 categories) or this file plus one diff from configs/scale/ (the first 2, 5,
# 10, 20 training categories; one category alone, the per-category control), run by
#   python -m lightning_canon.sweep --base configs/study_transfer.yaml --grid configs/scale/ \
#       --out results/transfer --eval-limit 200 --mapping-limit 200
#
# PER-ROW BUDGET: max_steps 4000 (the demo's 2800 and 1200 more: 22 categories share them),
# whatever the number of categories; the last checkpoint is evaluated. Generates
# data/synthetic_transfer/ once: 2700 sequences (100 per category) x 8 views at 96 px; the
# training categories' train and val splits one category per shard (train_categories picks
# files), held-out categories mixed. Measured: docs/study.md.
base: study.yaml

trainer:
  max_steps: 4000
  check_val_every_n_epoch: 10       # the frame check at 4000

data:
  init_args:
    # The world's training categories in its order (families interleaved); the scale and
    # single-category rows replace the list with its first n or one of them.
    train_categories: [car, chair, mug, table, airplane, bus, armchair, kettle, bottle, bench,
                       truck, sofa, teapot, desk, helicopter, can, pail, office_chair,
                       coffee_table, cabinet, drone, lamp]
    # A curriculum: the first 10 training categories until step 2300, the first 16 until step
    # 3150, then all of them (a no-op for rows of at most 10 categories, whose stream is the
    # same either way).
    category_schedule:
      - [0, 10]
      - [2300, 16]
      - [3150, null]
    train_shards: data/synthetic_transfer/train-*.tar
    val_shards: data/synthetic_transfer/val-*.tar              # 7 held-out instances per category
    # The convention mapping: each category's first shard, its first 8 training sequences.
    mapping_shards: data/synthetic_transfer/train-*-000000.tar
    # The held-out categories (van, stool, jug, watering_can, vase; mixed in their shards): the
    # first 25 shards (200 sequences, 40 per category) are scored; the other 38 fit each
    # held-out category's own convention mapping for the evaluation's heldout_own split.
    heldout_shards: data/synthetic_transfer/heldout-{000000..000024}.tar
    heldout_mapping_shards: data/synthetic_transfer/heldout-{000025..000062}.tar
    max_eval_groups: 176             # every mapping group (22 x 8) in the in-training check
    synthetic:
      out_dir: data/synthetic_transfer
      world: transfer
      shard_by_category: true
      sequences: 2700
      frames_per_sequence: 8
      image_size: 96
      seed: 0
      val_fraction: 0.07
      shard_size: 8
      workers: 2
      progress: false
