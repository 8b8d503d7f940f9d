"""The scoring protocol: the ORACLE's criterion, the mapping fallbacks, rows gathered in order."""

from __future__ import annotations

import math

import pytest
import torch

from lightning_canon.eval.mapping import oracle_cube_mapping
from lightning_canon.eval.protocol import (
    ConventionMappings,
    GatheredRows,
    PosePredictions,
    fit_mappings,
    frame_shared,
    mapping_angles,
    mapping_sources,
    score,
)
from lightning_canon.geometry.rotations import random_rotation, rotation_x, rotation_y


def _preds(R_pred, R_gt, cats, sym=1, ok=None) -> PosePredictions:
    n = len(cats)
    return PosePredictions.of(
        {
            "R_pred": R_pred,
            "R_gt": R_gt,
            "ok": torch.ones(n, dtype=torch.bool) if ok is None else ok,
            "symmetry": torch.full((n,), sym),
            "category": cats,
        }
    )


def _deg(x: float) -> torch.Tensor:
    return torch.tensor(math.radians(x), dtype=torch.float64)


def test_oracle_chooses_by_acc30_not_by_median():
    # R_pred = R_gt @ Y: under the identity 4 views are 29 deg off (Acc@30 0.4, median 55);
    # under C = R_y(90 deg) 3 views are exact and 3 are 35 deg off (Acc@30 0.3, median 35).
    # Acc@30 keeps the identity where the median would take C.
    g = torch.Generator().manual_seed(0)
    R_gt = random_rotation(10, generator=g).double()
    C = rotation_y(_deg(90.0))
    Y = torch.stack([rotation_x(_deg(29.0))] * 4 + [C.T] * 3 + [rotation_y(_deg(-55.0))] * 3)
    preds = _preds(R_gt @ Y, R_gt, ["car"] * 10)
    by_median = oracle_cube_mapping(preds.R_pred, preds.R_gt, 1, criterion="median")
    assert torch.allclose(by_median.B, C, atol=1e-9)
    scores = score(preds, None)
    assert scores.oracle["car"].index == 0 and scores.oracle["car"].criterion == "acc30"
    oracle = scores.results["oracle"]["symmetric"]["overall"]
    assert oracle["acc30"] == pytest.approx(0.4) and oracle["median_deg"] == pytest.approx(55.0)


def test_categories_without_a_mapping_use_the_global_one():
    g = torch.Generator().manual_seed(1)
    B = rotation_y(torch.tensor(0.4, dtype=torch.float64))
    R_gt = random_rotation(8, generator=g).double()
    mappings = fit_mappings(_preds(R_gt @ B.T, R_gt, ["car"] * 8))
    assert torch.allclose(mappings.global_B, B, atol=1e-9)
    assert mapping_sources(["car", "bus"], mappings) == {"bus": "global", "car": "category"}
    assert mapping_sources(["bus"], ConventionMappings({}, None)) == {"bus": "identity"}
    test = _preds(R_gt @ B.T, R_gt, ["bus"] * 8)
    mapped = score(test, mappings, oracle=False).results["mapped"]["raw"]["overall"]
    assert mapped["median_deg"] < 1e-6 and set(score(test, None).results) == {
        "unmapped",
        "oracle",
    }


def test_mapping_angles_are_symmetry_aware_and_frame_shared_counts_asymmetric_categories():
    pooled = random_rotation(1, generator=torch.Generator().manual_seed(3), dtype=torch.float64)[0]
    per_category = {
        "car": pooled @ rotation_y(_deg(10.0)),  # asymmetric, 10 deg off
        "chair": pooled @ rotation_x(_deg(90.0)),  # asymmetric, its own frame
        "mug": pooled @ rotation_y(_deg(-29.0)),  # asymmetric, just within 30 deg
        "table": pooled @ rotation_y(_deg(90.0)),  # 4-fold about up: the same frame
        "bench": pooled @ rotation_y(_deg(200.0)),  # 2-fold: 20 deg from a half turn
        "bottle": pooled @ rotation_y(_deg(77.0)) @ rotation_x(_deg(5.0)),  # continuous
    }
    classes = {"car": 1, "chair": 1, "mug": 1, "table": 4, "bench": 2, "bottle": 0}
    angles = mapping_angles(ConventionMappings(per_category, pooled), classes)
    expected = {"car": 10.0, "chair": 90.0, "mug": 29.0, "table": 0.0, "bench": 20.0, "bottle": 5.0}
    assert angles == pytest.approx(expected, abs=1e-6)
    # Over the three asymmetric categories: car and mug share the pooled frame, chair does not.
    assert frame_shared(angles, classes) == pytest.approx(2 / 3)
    assert frame_shared(angles, classes, threshold_deg=5.0) == 0.0
    assert frame_shared({"table": 0.0}, {"table": 4}) is None  # no asymmetric category
    assert frame_shared({"car": 0.0, "table": 0.0}, {"car": 1, "table": 4}) is None  # one: its own
    assert mapping_angles(ConventionMappings(per_category, None), classes) == {}


def test_gathered_rows_keep_each_field_and_name_in_order():
    rows = GatheredRows({"R": (3, 3), "ok": ()})
    assert rows.gather() is None
    for names in (["car", "bus"], ["mug"]):
        rows.update(names, R=torch.eye(3).expand(len(names), 3, 3), ok=torch.ones(len(names)))
    out = rows.gather()
    assert out["category"] == ["car", "bus", "mug"] and out["R"].shape == (3, 3, 3)
    assert out["ok"].dtype == torch.float64
    with pytest.raises(ValueError, match="ok must have shape"):
        rows.update(["car"], R=torch.eye(3)[None], ok=torch.ones(2))


CASES = ([3, 1], [2, 0], [0, 0])  # rows on rank 0 and rank 1


def _gather_on_rank(rank: int, port: int, out: str) -> None:
    import os

    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=2)
    try:
        for case, sizes in enumerate(CASES):
            rows = GatheredRows({"R": (3, 3), "ok": ()})
            n = sizes[rank]
            if n:
                names = [f"r{rank}_{i}" for i in range(n)]
                rows.update(names, R=torch.full((n, 3, 3), float(rank)), ok=torch.ones(n))
            torch.save(rows.gather(), f"{out}.{case}.{rank}")
    finally:
        dist.destroy_process_group()


def test_gathered_rows_are_the_same_on_every_rank_even_an_empty_one(tmp_path):
    import torch.multiprocessing as mp

    out = str(tmp_path / "rows")
    mp.spawn(_gather_on_rank, args=(29431, out), nprocs=2)
    for case, sizes in enumerate(CASES):
        expected = [f"r{rank}_{i}" for rank in (0, 1) for i in range(sizes[rank])]
        for rank in (0, 1):
            got = torch.load(f"{out}.{case}.{rank}", weights_only=False)
            if not expected:
                assert got is None
                continue
            assert got["category"] == expected
            assert got["R"][:, 0, 0].tolist() == [float(n[1]) for n in expected]
