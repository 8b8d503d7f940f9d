"""SequenceAligner recovers a planted sequence-to-cube rotation."""

from __future__ import annotations

import pytest
import torch
from training_helpers import intrinsics, look_at_cameras

from lightning_canon.geometry.mesh import cube_mesh, nearest_vertex, sphere_mesh
from lightning_canon.geometry.rasterize import rasterize
from lightning_canon.geometry.rotations import geodesic_deg, random_rotation
from lightning_canon.losses import softmax_summary
from lightning_canon.training.alignment import (
    SequenceAligner,
    aligned_cameras,
    correspondence_statistics,
    valid_on_grid,
)


def _planted_problem(
    G: int = 3, V: int = 3, size: int = 16, n: int = 8, seed: int = 0, sphere: bool = False
):
    """Logits that put all mass on the label of the true aligned render (uniform off it)."""
    g = torch.Generator().manual_seed(seed)
    mesh = sphere_mesh(6 * n * n - 12 * n + 8) if sphere else cube_mesh(n)
    R_cam_cube, t = look_at_cameras(G * V, generator=g)
    R_cube_seq = random_rotation(G, generator=g)
    # Cameras of the sequence frame: x_cam = R_cam_cube x_cube = R_cam_cube R_cube_seq x_seq.
    R_cam_seq = R_cam_cube.view(G, V, 3, 3) @ R_cube_seq[:, None]
    K = intrinsics(G * V, size)
    seq = rasterize(mesh.vertices, mesh.faces, K, R_cam_seq.flatten(0, 1), t, size)
    cube = rasterize(mesh.vertices, mesh.faces, K, R_cam_cube, t, size)
    labels = nearest_vertex(cube.points, mesh.vertices)  # (G*V, h, w)
    M = mesh.vertices.shape[0]
    cos = torch.full((G * V, M, size, size), -1.0)
    cos.scatter_(1, labels[:, None], 1.0)
    cos = torch.where(cube.mask[:, None], cos, torch.zeros_like(cos))  # no information there
    return {
        "mesh": mesh,
        "cos": cos.view(G, V, M, size, size),
        "points_seq": seq.points.view(G, V, size, size, 3),
        "visible": seq.mask.view(G, V, size, size),
        "R_cube_seq": R_cube_seq,
        "R_cam_seq": R_cam_seq,
        "R_cam_cube": R_cam_cube.view(G, V, 3, 3),
    }


@pytest.mark.parametrize("strategy", ["ransac", "wahba"])
def test_aligner_recovers_planted_rotation_sphere(strategy):
    # A sphere renders the same under any rotation: the pairs agree up to vertex quantisation.
    p = _planted_problem(sphere=True)
    aligner = SequenceAligner(strategy=strategy)
    res = aligner(p["cos"], 0.05, p["mesh"].vertices, p["points_seq"], p["visible"], step=3)
    err = geodesic_deg(res.R_cube_seq, p["R_cube_seq"])
    assert (err < 2.0).all(), err
    assert res.ok.all()
    assert (res.inlier_ratio > 0.95).all() and (res.align_cos > 0.98).all()


@pytest.mark.parametrize("strategy,tolerance", [("ransac", 5.0), ("wahba", 5.0)])
def test_aligner_recovers_planted_rotation_cube(strategy, tolerance):
    # On the cube, pairs of the unaligned and the aligned render only agree in direction
    # approximately (the cube is not rotation invariant): the residual bounds the accuracy.
    p = _planted_problem()
    aligner = SequenceAligner(strategy=strategy)
    res = aligner(p["cos"], 0.05, p["mesh"].vertices, p["points_seq"], p["visible"], step=3)
    err = geodesic_deg(res.R_cube_seq, p["R_cube_seq"])
    assert (err < tolerance).all(), err
    assert res.ok.all()
    assert torch.allclose(res.angle_deg, geodesic_deg(res.R_cube_seq, torch.eye(3)))
    R_cam_cube = aligned_cameras(p["R_cam_seq"], res.R_cube_seq)
    assert (geodesic_deg(R_cam_cube, p["R_cam_cube"]) < 3.0).all()


def test_ransac_ignores_outlier_views():
    p = _planted_problem(G=2, V=4, seed=1, sphere=True)
    cos = p["cos"].clone()
    cos[:, 0] = torch.roll(cos[:, 0], shifts=7, dims=1)  # one view of each sequence is garbage
    res = SequenceAligner("ransac")(cos, 0.05, p["mesh"].vertices, p["points_seq"], p["visible"])
    assert (geodesic_deg(res.R_cube_seq, p["R_cube_seq"]) < 3.0).all()


def test_none_strategy_is_identity():
    p = _planted_problem(G=2, V=2)
    res = SequenceAligner("none")(p["cos"], 0.1, p["mesh"].vertices, p["points_seq"], p["visible"])
    assert torch.equal(res.R_cube_seq, torch.eye(3).expand(2, 3, 3))
    assert torch.allclose(res.angle_deg, torch.zeros(2), atol=1e-4)


def test_start_step_keeps_the_initial_frame_until_then():
    p = _planted_problem(G=2, V=3, sphere=True)
    aligner = SequenceAligner("ransac", start_step=10)
    args = (p["cos"], 0.05, p["mesh"].vertices, p["points_seq"], p["visible"])
    before = aligner(*args, step=9)
    after = aligner(*args, step=10)
    assert aligner.keeps_identity(9) and not aligner.keeps_identity(10)
    assert torch.equal(before.R_cube_seq, torch.eye(3).expand(2, 3, 3))
    assert (geodesic_deg(after.R_cube_seq, p["R_cube_seq"]) < 2.0).all()
    # The statistics of the kept frame are still those of the predictions against it.
    assert (before.inlier_ratio < after.inlier_ratio).all()
    with pytest.raises(ValueError, match="start_step"):
        SequenceAligner("ransac", start_step=-1)


def test_aligner_is_deterministic_per_step_and_has_no_grad():
    p = _planted_problem(G=2, V=2)
    cos = p["cos"].clone().requires_grad_(True)
    aligner = SequenceAligner("ransac", seed=5)
    a = aligner(cos, 0.05, p["mesh"].vertices, p["points_seq"], p["visible"], step=7)
    b = aligner(cos, 0.05, p["mesh"].vertices, p["points_seq"], p["visible"], step=7)
    assert torch.equal(a.R_cube_seq, b.R_cube_seq)
    assert not a.R_cube_seq.requires_grad and not a.entropy.requires_grad


def test_invalid_strategy_raises():
    with pytest.raises(ValueError):
        SequenceAligner("icp")


def test_statistics_and_valid_grid():
    V = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    cos = torch.zeros(1, 3, 1, 2)
    cos[0, 1, 0, 0] = 50.0  # confident pixel
    v_match, entropy = correspondence_statistics(cos, 1.0, V)
    assert torch.allclose(v_match[0, 0, 0], torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)
    assert entropy[0, 0, 0] < 1e-6 and torch.isclose(entropy[0, 0, 1], torch.tensor(1.0))
    valid = torch.zeros(1, 8, 8, dtype=torch.bool)
    valid[:, :, :5] = True
    grid = valid_on_grid(valid, (2, 2))
    assert grid[0, :, 0].all() and not grid[0, :, 1].any()


def test_a_shared_summary_gives_the_same_alignment():
    p = _planted_problem(G=2, V=2)
    aligner = SequenceAligner("ransac", seed=5)
    args = (p["mesh"].vertices, p["points_seq"], p["visible"])
    a = aligner(p["cos"], 0.05, *args, step=3)
    summary = softmax_summary(p["cos"].flatten(0, 1), 0.05, p["mesh"].vertices)
    b = aligner(p["cos"], 0.05, *args, step=3, summary=summary)
    assert torch.equal(a.R_cube_seq, b.R_cube_seq) and torch.equal(a.entropy, b.entropy)
    with pytest.raises(ValueError, match="directions of every pixel"):
        correspondence_statistics(
            p["cos"], 0.05, p["mesh"].vertices, softmax_summary(p["cos"].flatten(0, 1), 0.05)
        )
