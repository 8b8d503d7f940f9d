"""CanonModule: one training step end to end, gradients, inference, optimiser, checkpoint."""

from __future__ import annotations

import math

import pytest
import torch
from training_helpers import fake_batch, tiny_net

from lightning_canon.data import schema
from lightning_canon.training.alignment import SequenceAligner
from lightning_canon.training.module import CanonModule, cosine_lr_factor

N_PER_EDGE = 4  # M = 56


def _module(backbone: str = "conv", strategy: str = "ransac", **kwargs) -> CanonModule:
    torch.manual_seed(0)
    return CanonModule(
        tiny_net(56, backbone), SequenceAligner(strategy), n_per_edge=N_PER_EDGE, **kwargs
    )


@pytest.mark.parametrize("backbone", ["conv", "vit"])
def test_backward_reaches_every_trainable_parameter_and_no_frozen_one(backbone):
    module = _module(backbone)
    terms = module.compute_losses(fake_batch())
    assert set(terms) >= {"loss", "corr_ce", "mask_loss", "label_acc", "entropy", "inlier_ratio"}
    assert all(torch.isfinite(v) for v in terms.values())
    terms["loss"].backward()
    frozen = [n for n, p in module.named_parameters() if not p.requires_grad]
    trainable = [(n, p) for n, p in module.named_parameters() if p.requires_grad]
    if backbone == "vit":
        assert frozen, "the LoRA ViT must have frozen weights"
    for n, p in module.named_parameters():
        if p.requires_grad:
            assert p.grad is not None, f"no gradient reached {n}"
        else:
            assert p.grad is None, f"frozen {n} received a gradient"
    # LoRA B starts at zero, so LoRA A's first gradient is exactly zero; all others move.
    silent = [n for n, p in trainable if p.grad.abs().sum() == 0 and "lora_A" not in n]
    assert not silent, silent


@pytest.mark.parametrize("strategy", ["ransac", "wahba", "none"])
def test_training_step_logs_and_returns_a_finite_loss(strategy):
    module = _module(strategy=strategy)
    logged = {}
    module.log_dict = lambda d, **kw: logged.update(d)
    module.log = lambda name, value, **kw: logged.update({name: value})
    loss = module.training_step(fake_batch(), 0)
    assert torch.isfinite(loss) and loss.requires_grad
    for key in (
        "train/loss",
        "train/corr_ce",
        "train/mask_loss",
        "train/label_acc",
        "train/entropy",
        "train/inlier_ratio",
        "train/align_cos",
        "train/align_angle_deg",
        "train/tau",
    ):
        assert key in logged, key
    if strategy == "none":
        assert float(logged["train/align_angle_deg"]) < 1e-3


def test_labels_come_from_the_initial_frame_before_the_aligner_starts():
    batch = fake_batch()
    labels = {}
    for name, aligner in {
        "none": SequenceAligner("none"),
        "delayed": SequenceAligner("ransac", start_step=5),  # global_step is 0 here
        "ransac": SequenceAligner("ransac"),
    }.items():
        torch.manual_seed(0)
        module = CanonModule(tiny_net(56, "conv"), aligner, n_per_edge=N_PER_EDGE)
        module.compute_losses(batch)
        labels[name] = module.last_targets["labels"][module.last_targets["mask"]]
    assert torch.equal(labels["delayed"], labels["none"])
    assert not torch.equal(labels["ransac"], labels["none"])  # a random net's alignment moves


def test_predict_pose_shapes_and_no_pose_on_empty_mask():
    module = _module().eval()
    batch = fake_batch(B=1, V=3)
    images = batch[schema.BATCH_IMAGE][0]
    K = batch[schema.BATCH_K][0]
    pose = module.predict_pose(images, K)
    assert pose["R"].shape == (3, 3, 3) and pose["t"].shape == (3, 3)
    assert pose["ok"].dtype == torch.bool and pose["points3d"].shape == (3, 16, 16, 3)
    # An all-invalid crop leaves no pixels: "no pose", identity, never a crash.
    empty = module.predict_pose(images, K, valid=torch.zeros(3, 32, 32, dtype=torch.bool))
    assert not empty["ok"].any() and (empty["num_points"] == 0).all()
    assert torch.allclose(empty["R"], torch.eye(3).expand(3, 3, 3))
    expected = module.predict_pose(images, K, readout="expected")
    assert expected["points3d"].abs().max() <= module.vertices.abs().max() + 1e-5


def test_predict_pose_recovers_pose_from_perfect_correspondences():
    from lightning_canon.geometry.mesh import nearest_vertex
    from lightning_canon.geometry.pnp import feature_grid_intrinsics
    from lightning_canon.geometry.rasterize import rasterize
    from lightning_canon.geometry.rotations import geodesic_deg

    module = CanonModule(tiny_net(1016), n_per_edge=14, pnp_min_points=10).eval()
    batch = fake_batch(B=2, V=1, size=32, seed=3)
    images = batch[schema.BATCH_IMAGE][:, 0]
    K = batch[schema.BATCH_K][:, 0]
    R = batch[schema.BATCH_R][:, 0]
    t = batch[schema.BATCH_T][:, 0]
    raster = rasterize(
        module.vertices, module.faces, feature_grid_intrinsics(K, (32, 32), (16, 16)), R, t, 16
    )
    labels = nearest_vertex(raster.points, module.vertices)
    cos = torch.full((2, 1016, 16, 16), -1.0).scatter_(1, labels[:, None], 1.0)

    def fake_forward(images, vertices):
        return {"cos_logits": cos, "mask_logits": torch.where(raster.mask, 10.0, -10.0)}

    module.net.forward = fake_forward
    pose = module.predict_pose(images, K)
    assert pose["ok"].all()
    assert (geodesic_deg(pose["R"], R) < 8.0).all()


def test_configure_optimizers_groups_and_cosine():
    module = _module("vit", lr=1e-3, min_lr=1e-4, lora_lr=1e-4, weight_decay=0.05)

    class _Trainer:
        estimated_stepping_batches = 100
        max_steps = 100

    module.trainer = _Trainer()  # type: ignore[assignment]
    conf = module.configure_optimizers()
    groups = conf["optimizer"].param_groups
    by_lr = sorted((g["lr"], g["weight_decay"], len(g["params"])) for g in groups)
    assert [g[0] for g in by_lr] == pytest.approx([1e-4, 1e-3, 1e-3])
    assert {g[1] for g in by_lr if g[0] == pytest.approx(1e-3)} == {0.0, 0.05}
    n_opt = sum(len(g["params"]) for g in groups)
    assert n_opt == sum(1 for p in module.parameters() if p.requires_grad)
    assert cosine_lr_factor(0, 100, 0.1) == pytest.approx(1.0)
    assert cosine_lr_factor(99, 100, 0.1) == pytest.approx(0.1)
    assert cosine_lr_factor(49, 100, 0.1) == pytest.approx(0.55, abs=0.02)
    assert math.isclose(cosine_lr_factor(0, 100, 0.1, warmup_steps=10), 0.1)


def test_fused_optimizer_option_steps_like_the_plain_one():
    torch.manual_seed(0)
    plain = _module("conv", lr=1e-2)
    fused = _module("conv", lr=1e-2, fused_optimizer=True)
    fused.net.load_state_dict(plain.net.state_dict())
    opts = [m.make_optimizer() for m in (plain, fused)]
    assert opts[1].defaults["fused"] and not opts[0].defaults.get("fused")
    for module, opt in zip((plain, fused), opts, strict=True):
        for p in module.net.parameters():
            p.grad = torch.ones_like(p)
        opt.step()
    for a, b in zip(plain.net.parameters(), fused.net.parameters(), strict=True):
        assert torch.allclose(a, b, atol=1e-6)


def test_mismatched_vertex_count_is_reported():
    with pytest.raises(ValueError, match="num_vertices"):
        CanonModule(tiny_net(57), n_per_edge=N_PER_EDGE)


def _net_config(**extra) -> dict:
    return {
        "class_path": "lightning_canon.models.CanonNet",
        "init_args": {
            "backbone": {
                "class_path": "lightning_canon.models.ConvBackbone",
                "init_args": {"channels": [8, 16], "first_stride": 2, "convs_per_stage": 0},
            },
            "decoder_channels": 16,
            "mesh_dim": 16,
            "mesh_heads": 2,
            "mesh_ffn": 32,
            "embed_dim": 16,
            "mask_hidden": 8,
            **extra,
        },
    }


@pytest.mark.parametrize("mesh", [{"n_per_edge": 3}, {"mesh": "sphere", "num_vertices": 30}])
def test_the_network_is_sized_by_the_mesh_and_the_checkpoint_rebuilds_it(tmp_path, mesh):
    import lightning as L
    from lightning.pytorch.cli import instantiate_module
    from lightning.pytorch.core.mixins.hparams_mixin import _given_hyperparameters_context

    config = {"net": _net_config(), **mesh}
    with _given_hyperparameters_context(
        hparams=dict(config), instantiator="lightning.pytorch.cli.instantiate_module"
    ):
        module = instantiate_module(CanonModule, config)
    M = 26 if "n_per_edge" in mesh else 30
    assert module.num_vertices == module.net.num_vertices == M
    assert module.net.mesh_decoder.query_embed.num_embeddings == M
    assert "num_vertices" not in module.hparams["net"]["init_args"]
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False)
    trainer.strategy.connect(module)
    trainer.save_checkpoint(tmp_path / "new.ckpt")
    loaded = CanonModule.load_from_checkpoint(tmp_path / "new.ckpt", weights_only=True)
    assert loaded.net.num_vertices == M
    for a, b in zip(module.state_dict().values(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_a_config_that_still_states_num_vertices_loads_or_says_what_to_drop():
    from lightning.pytorch.cli import instantiate_module

    # Configs and checkpoints written when configs stated M: the same M loads as before.
    same = instantiate_module(CanonModule, {"net": _net_config(num_vertices=26), "n_per_edge": 3})
    assert same.net.num_vertices == 26
    with pytest.raises(ValueError, match="drop num_vertices from the net's init_args"):
        instantiate_module(CanonModule, {"net": _net_config(num_vertices=56), "n_per_edge": 3})
