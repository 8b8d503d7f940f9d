"""Modes of the aligned frames per category, and their picture."""

from __future__ import annotations

import math

import torch
from PIL import Image

from lightning_canon.eval.frames import (
    category_frames,
    frame_modes,
    mean_agreement,
    plot_frames,
    sphere_coordinates,
)
from lightning_canon.geometry.rotations import rotation_y


def _random_rotation(generator: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64, generator=generator))
    q = q * torch.sign(torch.diagonal(r))
    return q if torch.det(q) > 0 else -q


def _jittered(R: torch.Tensor, n: int, deg: float, generator: torch.Generator) -> torch.Tensor:
    """n rotations within about ``deg`` of R (small random axis-angle on the left)."""
    out = []
    for _ in range(n):
        w = torch.randn(3, dtype=torch.float64, generator=generator)
        w = w / w.norm() * math.radians(deg)
        W = torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        out.append(torch.linalg.matrix_exp(W) @ R)
    return torch.stack(out)


def test_one_mode():
    g = torch.Generator().manual_seed(0)
    F = _jittered(_random_rotation(g), 10, 5.0, g)
    modes = frame_modes(F, 1)
    assert modes.sizes == [10]
    assert modes.labels.tolist() == [0] * 10


def test_two_modes_half_a_turn_apart():
    g = torch.Generator().manual_seed(1)
    R = _random_rotation(g)
    flipped = R @ rotation_y(torch.tensor(math.pi, dtype=torch.float64))
    F = torch.cat([_jittered(R, 6, 5.0, g), _jittered(flipped, 4, 5.0, g)])
    modes = frame_modes(F, 1)
    assert modes.sizes == [6, 4]
    assert modes.labels.tolist() == [0] * 6 + [1] * 4


def test_turns_about_y_are_one_mode_for_a_symmetric_class():
    g = torch.Generator().manual_seed(2)
    R = _random_rotation(g)
    turns = rotation_y(torch.linspace(0, 2 * math.pi, 9, dtype=torch.float64)[:-1])  # (8, 3, 3)
    F = R @ turns
    assert frame_modes(F, 0).sizes == [8]  # continuous about y: one mode
    assert len(frame_modes(F, 1).sizes) > 1  # no symmetry: 45 deg apart are distinct
    half = R @ rotation_y(torch.tensor([0.0, math.pi], dtype=torch.float64))
    assert frame_modes(half, 2).sizes == [2]


def test_category_frames_reports_modes_and_agreement():
    g = torch.Generator().manual_seed(3)
    a = _jittered(_random_rotation(g), 5, 3.0, g)
    b = _jittered(_random_rotation(g), 3, 3.0, g)
    F = torch.cat([a, b])
    cats = ["mug"] * 5 + ["chair"] * 3
    summary = category_frames(F, cats, [1] * 8)
    assert summary["mug"] == {
        "symmetry": 1,
        "sequences": 5,
        "num_modes": 1,
        "mode_sizes": [5],
        "agreement": 1.0,
        "heldout": False,
    }
    assert summary["chair"]["mode_sizes"] == [3]


def test_held_out_categories_are_marked_and_averaged_apart():
    g = torch.Generator().manual_seed(5)
    F = torch.cat(
        [
            _jittered(_random_rotation(g), 4, 3.0, g),  # mug: one mode
            torch.stack([_random_rotation(g) for _ in range(4)]),  # van: scattered
            _jittered(_random_rotation(g), 1, 3.0, g),  # jug: one sequence, no agreement
        ]
    )
    cats = ["mug"] * 4 + ["van"] * 4 + ["jug"]
    summary = category_frames(F, cats, [1] * 9, heldout={"van", "jug"})
    assert [summary[c]["heldout"] for c in ("mug", "van", "jug")] == [False, True, True]
    means = mean_agreement(summary)
    assert means["training"] == 1.0
    assert means["heldout"] == summary["van"]["agreement"] < 1.0  # jug has none to average
    assert mean_agreement(category_frames(F[:4], cats[:4], [1] * 4))["heldout"] is None


def test_sphere_coordinates_put_cube_y_at_the_pole_and_z_at_the_centre():
    lon, lat = sphere_coordinates(torch.eye(3, dtype=torch.float64))  # rows: x, y, z
    assert torch.allclose(lat, torch.tensor([0.0, math.pi / 2, 0.0], dtype=torch.float64))
    assert math.isclose(float(lon[0]), math.pi / 2) and math.isclose(float(lon[2]), 0.0)


def test_plot_has_one_panel_per_category(tmp_path, monkeypatch):
    import matplotlib.figure

    g = torch.Generator().manual_seed(4)
    F = torch.stack([_random_rotation(g) for _ in range(6)])
    cats = ["bottle", "bottle", "car", "car", "table", "table"]
    panels = []
    save = matplotlib.figure.Figure.savefig

    def spy(fig, *args, **kwargs):
        panels.append([ax.get_title() for ax in fig.axes])
        return save(fig, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    path = plot_frames(tmp_path / "frames.png", F, cats, [0, 0, 1, 1, 4, 4])
    assert Image.open(path).format == "PNG"
    (titles,) = panels
    assert len(titles) == 3
    assert titles[0].startswith("bottle (sym 0: x, z free about y)")
    assert titles[1].startswith("car (sym 1)") and "mode(s) of 2" in titles[1]
    assert "quarter turns about y free" in titles[2]
    summary = category_frames(F, cats, [0, 0, 1, 1, 4, 4], heldout={"car"})
    plot_frames(tmp_path / "held.png", F, cats, [0, 0, 1, 1, 4, 4], summary)
    assert panels[1][2].startswith("car (sym 1, held out)")  # held-out panels come last
    assert "held out" not in panels[1][0] + panels[1][1]
