"""Schedules, PnP validation aggregation and the image logger."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from training_helpers import fake_batch, tiny_net

from lightning_canon.geometry.rotations import random_rotation, rotation_y
from lightning_canon.training import (
    AugmentationSchedule,
    CanonModule,
    CorrespondenceImageLogger,
    PnPValidation,
    TemperatureSchedule,
)
from lightning_canon.training.callbacks import temperature_at


def test_temperature_schedule_follows_the_paper():
    assert temperature_at(0.0) == pytest.approx(0.20)
    assert temperature_at(0.15) == pytest.approx((0.20 + 0.17) / 2)
    assert temperature_at(0.3) == pytest.approx(0.17)
    assert temperature_at(0.55) == pytest.approx((0.17 + 0.13) / 2)
    assert temperature_at(0.8) == pytest.approx(0.13)
    assert temperature_at(1.0) == pytest.approx(0.10)
    taus = [temperature_at(t) for t in np.linspace(0, 1, 101)]
    assert all(a >= b - 1e-12 for a, b in zip(taus[:-1], taus[1:], strict=True))
    with pytest.raises(ValueError):
        temperature_at(0.5, boundaries=(0.5,), values=(0.2, 0.1))


def test_temperature_callback_sets_tau_from_the_step():
    module = SimpleNamespace(tau=None)
    module.set_tau = lambda v: setattr(module, "tau", v)
    trainer = SimpleNamespace(global_step=0, estimated_stepping_batches=11, max_steps=11)
    cb = TemperatureSchedule()
    cb.on_train_start(trainer, module)
    assert module.tau == pytest.approx(0.2)
    trainer.global_step = 10
    cb.on_train_batch_start(trainer, module, None, 0)
    assert module.tau == pytest.approx(0.1)


def test_augmentation_schedule_pushes_the_step():
    seen = []
    dm = SimpleNamespace(set_global_step=seen.append, geometric_aug_start_step=7500)
    trainer = SimpleNamespace(global_step=42, datamodule=dm)
    cb = AugmentationSchedule(geometric_start_step=10)
    cb.setup(trainer, None, "fit")
    cb.on_train_start(trainer, None)
    trainer.global_step = 43
    cb.on_train_batch_start(trainer, None, None, 0)
    assert seen == [42, 43] and dm.geometric_aug_start_step == 10


def _outputs(R_gt, R_pred, ok, cats, sym):
    return {
        "R_pred": R_pred.float(),
        "R_gt": R_gt.float(),
        "ok": ok,
        "symmetry": torch.as_tensor(sym),
        "category": cats,
    }


def test_pnp_validation_maps_conventions_per_category():
    g = torch.Generator().manual_seed(0)
    n = 40
    B_car = random_rotation(1, generator=g)[0].double()
    B_mug = random_rotation(1, generator=g)[0].double()
    cb = PnPValidation()
    for idx in (0, 1):  # 0 = mapping loader, 1 = evaluation loader
        R_gt = random_rotation(n, generator=g).double()
        cats = ["car"] * (n // 2) + ["mug"] * (n // 2)
        B = torch.stack([B_car if c == "car" else B_mug for c in cats])
        R_pred = R_gt @ B.transpose(-1, -2)  # R_gt = R_pred @ B
        ok = torch.ones(n, dtype=torch.bool)
        if idx == 1:
            ok[:4] = False  # failures count as misses
            R_pred[4:8] = random_rotation(4, generator=g).double()  # and wild outliers
        cb._collect(_outputs(R_gt, R_pred, ok, cats, [1] * n), idx)
    metrics = cb.compute()
    assert metrics["val/acc30"] == pytest.approx(32 / 40, abs=1 / 40)
    assert metrics["val/pnp_ok"] == pytest.approx(36 / 40)
    assert metrics["val/mapping_acc30"] == pytest.approx(1.0)
    assert metrics["val/median_deg"] < 1.0
    assert "val/acc30/car" in metrics and "val/acc30/mug" in metrics
    assert metrics["val/oracle_acc30"] <= 1.0


def test_pnp_validation_logs_frame_agreement_of_the_mapping_sequences():
    g = torch.Generator().manual_seed(2)
    views, groups = 3, 8
    n = views * groups
    R_gt = random_rotation(n, generator=g).double()
    ok = torch.ones(n, dtype=torch.bool)
    cats = ["car"] * n
    shared = random_rotation(1, generator=g)[0]
    frames = torch.stack([shared] * 6 + list(random_rotation(2, generator=g)))  # 6 of 8 agree
    mapping = {**_outputs(R_gt, R_gt, ok, cats, [1] * n), "frame": frames.float()}
    cb = PnPValidation()
    cb._collect(mapping, 0)
    cb._collect(_outputs(R_gt, R_gt, ok, cats, [1] * n), 1)
    metrics = cb.compute()
    assert metrics["val/frame_agree30"] == pytest.approx(5 / 7)
    assert metrics["val/frame_agree30/car"] == pytest.approx(5 / 7)
    cb._reset()
    assert cb._frames.update_count == 0


def test_pnp_validation_scores_an_unlabelled_frames_loader_by_view_agreement():
    # Loaders named by the datamodule: a benchmark's mapping and val sets (V = 1, labelled) and
    # a frames set of unlabelled multi-view groups. The frames set gives only view agreement,
    # and the pose metrics still come from the labelled sets.
    g = torch.Generator().manual_seed(4)
    cb = PnPValidation()
    trainer = SimpleNamespace(
        datamodule=SimpleNamespace(val_loader_names=["mapping", "val", "frames"]),
        sanity_checking=False,
    )
    cb.on_validation_epoch_start(trainer, None)
    n = 12
    for idx in (0, 1):
        R_gt = random_rotation(n, generator=g).double()
        ok = torch.ones(n, dtype=torch.bool)
        cb._collect(_outputs(R_gt, R_gt, ok, ["car"] * n, [1] * n), idx)
    G, V = 4, 4
    R_cam_seq = random_rotation(G * V, generator=g).view(G, V, 3, 3)
    R_seq_cube = random_rotation(G, generator=g)
    R_pred = (R_cam_seq @ R_seq_cube[:, None]).flatten(0, 1)
    R_pred[1] = random_rotation(1, generator=g)[0]  # group 0 (a chair): one view strays
    frames_out = {
        "R_pred": R_pred,
        "ok": torch.ones(G * V, dtype=torch.bool),
        "category": [c for c in ["chair", "mug", "mug", "mug"] for _ in range(V)],
    }
    cb.on_validation_batch_end(trainer, None, frames_out, {"R_cam_seq": R_cam_seq}, 0, 2)
    metrics = cb.compute()
    assert metrics["val/acc30"] == pytest.approx(1.0) and metrics["val/mapping_acc30"] == 1.0
    assert metrics["val/view_agree30/chair"] == pytest.approx(2 / 3)
    assert metrics["val/view_agree30/mug"] == pytest.approx(1.0)
    assert metrics["val/view_agree30"] == pytest.approx((2 / 3 + 1.0) / 2)
    assert "val/frame_agree30" not in metrics  # needs labelled multi-view groups
    # Only a frames set: view agreement alone, no pose metrics.
    cb._reset()
    cb.on_validation_batch_end(trainer, None, frames_out, {"R_cam_seq": R_cam_seq}, 0, 2)
    only = {"val/view_agree30", "val/view_agree30/chair", "val/view_agree30/mug"}
    assert set(cb.compute()) == only
    # Without a frames loader (the demo's mapping + val) nothing of the kind is logged.
    trainer.datamodule.val_loader_names = ["mapping", "val"]
    cb.on_validation_epoch_start(trainer, None)
    cb.on_validation_batch_end(trainer, None, frames_out, {"R_cam_seq": R_cam_seq}, 0, 2)
    assert cb._views.update_count == 0 and cb.compute() == {}


def test_validation_step_returns_the_aligned_frame_of_each_group():
    # With the aligner off ("none"), the aligned frame is the sequence frame, so the returned
    # frame must be R_cam_seq^T R_cam_obj of any view: R_seq_obj of the group.
    from lightning_canon.training import SequenceAligner

    torch.manual_seed(0)
    batch = fake_batch(B=2, V=3, size=32)
    R_seq_obj = random_rotation(2, generator=torch.Generator().manual_seed(3))
    batch["R_cam_obj"] = batch["R_cam_seq"] @ R_seq_obj[:, None]
    batch["symmetry"] = torch.ones(2, dtype=torch.long)
    module = CanonModule(tiny_net(56), SequenceAligner("none"), n_per_edge=4).eval()
    out = module.validation_step(batch, 0)
    assert out["frame"].shape == (2, 3, 3)
    assert torch.allclose(out["frame"], R_seq_obj, atol=1e-5)
    assert out["R_pred"].shape == (6, 3, 3)


def test_pnp_validation_oracle_finds_cube_rotations_and_respects_symmetry():
    g = torch.Generator().manual_seed(1)
    n = 16
    R_gt = random_rotation(n, generator=g).double()
    cube = rotation_y(torch.tensor(math.pi / 2, dtype=torch.float64))
    cb = PnPValidation()
    # No mapping data: the identity mapping is used, the oracle finds the cube rotation.
    ok = torch.ones(n, dtype=torch.bool)
    cb._collect(_outputs(R_gt, R_gt @ cube.T, ok, ["b"] * n, [1] * n), 1)
    metrics = cb.compute()
    assert metrics["val/acc30"] < 0.5 and metrics["val/oracle_acc30"] == pytest.approx(1.0)
    # A 180-degree yaw flip is free for a 2-fold symmetric category.
    cb = PnPValidation()
    flip = rotation_y(torch.tensor(math.pi, dtype=torch.float64))
    cb._collect(_outputs(R_gt, R_gt, ok, ["bench"] * n, [2] * n), 0)
    cb._collect(_outputs(R_gt, R_gt @ flip, ok, ["bench"] * n, [2] * n), 1)
    assert cb.compute()["val/acc30"] == pytest.approx(1.0)


def test_image_logger_renders_a_panel():
    module = CanonModule(tiny_net(56), n_per_edge=4).eval()
    batch = fake_batch(B=1, V=3)
    module.compute_losses(batch)  # fills last_targets
    panel = CorrespondenceImageLogger(num_images=2, size=64).render(module, batch)
    assert panel.shape == (2 * 64, 4 * 64, 3) and panel.dtype == np.uint8
