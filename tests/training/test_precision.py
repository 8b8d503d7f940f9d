"""``precision: bf16-mixed`` on the CPU: a real Trainer fit + validation of a tiny network.

CPU autocast runs the network in bfloat16 exactly as CUDA autocast would on the GPU (the same
op lists decide which ops drop to bf16), so this is the mixed-precision path of the paper's run
short of the device. The alignment, the renders and PnP are documented to run in fp32 with
autocast off: the test records the dtypes and the autocast state where they are computed.
"""

from __future__ import annotations

import math

import pytest
import torch
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.plugins.precision import MixedPrecision
from torch import Tensor
from training_helpers import fake_batch, tiny_net

from lightning_canon.data import schema
from lightning_canon.training import CanonModule, alignment
from lightning_canon.training import module as module_file


def _eval_batches(n: int, seed: int) -> list[dict]:
    out = []
    for i in range(n):
        b = fake_batch(B=2, V=2, size=32, seed=seed + i)
        b[schema.BATCH_R_GT] = b[schema.BATCH_R].clone()  # groups with truth: the frame path
        b[schema.BATCH_SYMMETRY] = torch.ones(2, dtype=torch.long)
        out.append(b)
    return out


def _loader(batches: list[dict]) -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader(batches, batch_size=None, shuffle=False)


class _Losses(Callback):
    def __init__(self) -> None:
        self.losses: list[float] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.losses.append(float(outputs["loss"]))


def _recorder(monkeypatch, owner, name: str, calls: list[dict], tensors: tuple[int, ...]):
    original = getattr(owner, name)

    def wrapped(*args, **kwargs):
        calls.append(
            {
                "autocast": torch.is_autocast_enabled("cpu"),
                "dtypes": [args[i].dtype for i in tensors],
            }
        )
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapped)


def test_bf16_mixed_fit_validate_checkpoint_on_cpu(tmp_path, monkeypatch):
    torch.manual_seed(0)
    model = CanonModule(tiny_net(56), n_per_edge=4, fused_optimizer=True)
    losses_in: list[dict] = []
    wahba: list[dict] = []
    pnp: list[dict] = []
    raster: list[dict] = []
    _recorder(monkeypatch, alignment, "ransac_wahba", wahba, (0, 1, 2))  # src, dst, weights
    _recorder(monkeypatch, module_file, "solve_pnp_batch", pnp, (0, 1, 2))  # p2d, p3d, K
    _recorder(monkeypatch, module_file, "rasterize", raster, (2, 3, 4))  # K, R, t
    _recorder(monkeypatch, module_file, "render_box", raster, (1, 2, 3))  # K, R, t (the cube)
    _recorder(monkeypatch, module_file, "correspondence_loss", losses_in, (0,))  # cos logits
    model.aligner.start_step = 0  # RANSAC from the first step

    losses = _Losses()
    checkpoint = ModelCheckpoint(dirpath=tmp_path / "ckpt", filename="last", save_top_k=1)
    trainer = Trainer(
        accelerator="cpu",
        devices=1,
        precision="bf16-mixed",
        max_steps=3,
        gradient_clip_val=1.0,  # with the fused AdamW: clipped by the module under bf16
        limit_val_batches=1,
        num_sanity_val_steps=0,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[losses, checkpoint],
        default_root_dir=tmp_path,
    )
    trainer.fit(model, _loader(_eval_batches(3, 0)), _loader(_eval_batches(1, 10)))

    assert trainer.global_step == 3 and len(losses.losses) == 3
    assert all(math.isfinite(x) for x in losses.losses), losses.losses
    assert all(math.isfinite(float(v)) for v in trainer.callback_metrics.values())
    assert trainer.optimizers[0].defaults.get("fused")  # bf16 + clipping keep the fused AdamW
    # The network really ran under bf16 autocast.
    assert losses_in and all(c["dtypes"] == [torch.bfloat16] for c in losses_in), losses_in
    # Training (3 steps) and validation (one batch of groups with truth) both aligned.
    assert len(wahba) >= 4
    assert all(not c["autocast"] and c["dtypes"] == [torch.float32] * 3 for c in wahba), wahba
    assert raster and all(not c["autocast"] for c in raster)
    assert all(c["dtypes"] == [torch.float32] * 3 for c in raster), raster
    assert pnp and all(not c["autocast"] for c in pnp)
    assert all(c["dtypes"] == [torch.float64] * 3 for c in pnp), pnp
    # The parameters and the optimiser state stay fp32 (autocast casts on the fly).
    assert all(p.dtype == torch.float32 for p in model.parameters())

    path = tmp_path / "ckpt" / "last.ckpt"
    assert path.exists()
    # Built by hand, the module pickles the net itself into the hyperparameters.
    reloaded = CanonModule.load_from_checkpoint(path, map_location="cpu", weights_only=False)
    for name, tensor in model.state_dict().items():
        torch.testing.assert_close(reloaded.state_dict()[name], tensor, rtol=0, atol=0, msg=name)
    batch = _eval_batches(1, 20)[0]
    images, K = batch[schema.BATCH_IMAGE].flatten(0, 1), batch[schema.BATCH_K].flatten(0, 1)
    model.eval()
    reloaded.eval()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        a, b = model.predict_pose(images, K), reloaded.predict_pose(images, K)
    torch.testing.assert_close(a["R"], b["R"])
    assert a["R"].dtype == torch.float32 and torch.isfinite(a["R"]).all()


@pytest.mark.parametrize(
    ("precision", "fused"), [("32-true", True), ("bf16-mixed", True), ("16-mixed", False)]
)
def test_fused_optimizer_only_where_lightning_clips_it(precision, fused, tmp_path):
    # float16 carries a loss scale, which a fused optimiser unscales inside its step: Lightning
    # refuses to clip there, and the module falls back to the plain AdamW (with a warning).
    # Lightning turns "16-mixed" on a CPU into bf16: float16's plugin (and GradScaler) is given.
    model = CanonModule(tiny_net(56), n_per_edge=4, fused_optimizer=True)
    if precision == "16-mixed":
        setting = {"plugins": [MixedPrecision("16-mixed", "cpu")]}
    else:
        setting = {"precision": precision}
    trainer = Trainer(accelerator="cpu", **setting, gradient_clip_val=1.0,
                      max_steps=1, logger=False, enable_progress_bar=False,
                      enable_model_summary=False, enable_checkpointing=False,
                      default_root_dir=tmp_path)  # fmt: skip
    trainer.fit(model, _loader(_eval_batches(1, 0)))
    assert bool(trainer.optimizers[0].defaults.get("fused")) is fused


class _GradNorms(Callback):
    """The gradients' global norm before clipping, and norm and largest entry at the step."""

    def __init__(self) -> None:
        self.before: list[float] = []
        self.at_step: list[float] = []
        self.largest_at_step: list[float] = []

    @staticmethod
    def _grads(module) -> Tensor:
        return torch.cat([p.grad.flatten() for p in module.parameters() if p.grad is not None])

    def _norm(self, module) -> float:
        return float(self._grads(module).norm())

    def on_fit_start(self, trainer, pl_module) -> None:
        optimizer = trainer.optimizers[0]
        step = optimizer.step

        def recorded(closure):
            # Lightning's closure runs the step, its backward and the clipping.
            def measured():
                loss = closure()
                self.at_step.append(self._norm(pl_module))
                self.largest_at_step.append(float(self._grads(pl_module).abs().max()))
                return loss

            return step(measured)

        optimizer.step = recorded

    def on_before_optimizer_step(self, trainer, pl_module, optimizer) -> None:
        self.before.append(self._norm(pl_module))


@pytest.mark.parametrize("algorithm", ["norm", "value"])
def test_the_fused_optimizer_steps_on_clipped_gradients_under_bf16(algorithm, tmp_path):
    torch.manual_seed(0)
    clip = 1e-3  # far below the gradients of an untrained network
    model = CanonModule(tiny_net(56), n_per_edge=4, fused_optimizer=True)
    norms = _GradNorms()
    trainer = Trainer(accelerator="cpu", precision="bf16-mixed", gradient_clip_val=clip,
                      gradient_clip_algorithm=algorithm, max_steps=2, logger=False,
                      enable_progress_bar=False, enable_model_summary=False,
                      enable_checkpointing=False, callbacks=[norms],
                      default_root_dir=tmp_path)  # fmt: skip
    trainer.fit(model, _loader(_eval_batches(2, 0)))
    assert trainer.optimizers[0].defaults.get("fused")
    assert len(norms.before) == len(norms.at_step) == 2
    assert min(norms.before) > 10 * clip, norms.before
    at_most = clip * (1 + 1e-5)  # float32 rounding of the clip value
    if algorithm == "norm":
        assert all(n <= at_most for n in norms.at_step), norms.at_step
    else:  # every gradient entry within [-clip, clip]
        assert all(m <= at_most for m in norms.largest_at_step), norms.largest_at_step
        assert all(n > 10 * clip for n in norms.at_step), norms.at_step  # clipped entries only
