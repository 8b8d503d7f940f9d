"""Train, validate, test or predict with lightning_canon: ``python train.py --help``.

See :mod:`lightning_canon.training.cli` for usage; the configs live in ``configs/``. A dataset
folder that disagrees with its ``manifest.json`` (or that a killed writer left), a shard or
file that does not exist and unusable backbone weights stop the run with one line on stderr
and exit code 2.
"""

import os
import sys

if __name__ == "__main__":
    # OpenMP threads that spin while waiting stall when the cores are shared with dataloader
    # workers (measured on 2 busy cores: the rasterizer 50x and a training step 10x slower).
    # Must be set before torch loads its OpenMP runtime; an explicit setting wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    from lightning_canon.training.cli import run

    sys.exit(run())
