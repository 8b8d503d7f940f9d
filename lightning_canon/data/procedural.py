"""Procedural object categories built from coloured parts, for the synthetic world.

Every instance is one triangle mesh with a colour per face, in its **canonical object frame**:

- ``+y`` is up, ``+z`` is the object's front (the way a car or truck drives, the way a chair's or
  sofa's seat faces, an airplane's nose, a teapot's spout, the side of a mug that carries its
  logo), so ``+x = y x z`` is the object's own left (the viewer's right when looking at the front).
  A mug's handle points to ``+x``.
- The mesh is centred at the centre of its axis-aligned bounding box, and scaled so that box has
  diagonal 1 (the canonical cube's diagonal).

Instances vary in proportions and colours. Semantic parts carry the same appearance cue in every
instance (dark tyres, light windscreens, yellow-white headlights and red tail lights, a dark
radome, a white-and-red mug logo, cushions lighter than frames, ...), so appearance tells front
from back even where the silhouette does not. Symmetric categories are symmetric in shape *and*
colour: ``bottle`` about the up axis (continuous, up to the 32-fold tessellation), ``bench``
under ``R_y(180 deg)``, ``table`` under ``R_y(90 deg)``.
"""

from __future__ import annotations

import colorsys
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import trimesh

__all__ = [
    "ASYMMETRIC_CATEGORIES",
    "CATEGORIES",
    "SYMMETRIC_CATEGORIES",
    "SYMMETRY",
    "ProceduralMesh",
    "make_instance",
]

#: Symmetry class per category (0 continuous about +y, 1 none, 2 and 4 fold about +y).
SYMMETRY: dict[str, int] = {
    "car": 1,
    "truck": 1,
    "chair": 1,
    "sofa": 1,
    "mug": 1,
    "airplane": 1,
    "teapot": 1,
    "bottle": 0,
    "bench": 2,
    "table": 4,
}
CATEGORIES: tuple[str, ...] = tuple(SYMMETRY)
ASYMMETRIC_CATEGORIES: tuple[str, ...] = tuple(c for c, s in SYMMETRY.items() if s == 1)
SYMMETRIC_CATEGORIES: tuple[str, ...] = tuple(c for c, s in SYMMETRY.items() if s != 1)

Vec3 = tuple[float, float, float]
Color = tuple[float, float, float] | np.ndarray

# Sections of every surface of revolution about +y; a multiple of 4 so that the 4-fold and
# 2-fold categories stay exactly symmetric.
_SECTIONS = 32

# Appearance cues shared by every instance (RGB in [0, 1]).
_TYRE = (0.08, 0.08, 0.09)
_GLASS_FRONT = (0.78, 0.88, 0.97)
_GLASS_SIDE = (0.62, 0.74, 0.86)
_GLASS_REAR = (0.16, 0.19, 0.24)
_HEADLIGHT = (1.0, 0.97, 0.7)
_TAILLIGHT = (0.85, 0.05, 0.05)
_GRILLE = (0.12, 0.12, 0.13)
_CHASSIS = (0.2, 0.2, 0.22)


class ProceduralMesh(NamedTuple):
    """One instance in its canonical object frame (+y up, +z front, bbox diagonal 1).

    Attributes:
        vertices: (N, 3) float64 vertex positions.
        faces: (F, 3) int64 vertex indices.
        face_colors: (F, 3) float64 RGB in [0, 1].
        category: category name.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_colors: np.ndarray
    category: str


class _Parts:
    """Collects coloured part meshes and merges them into one :class:`ProceduralMesh`."""

    def __init__(self) -> None:
        self._meshes: list[trimesh.Trimesh] = []
        self._colors: list[np.ndarray] = []

    def add(self, mesh: trimesh.Trimesh, color: Color) -> None:
        """Append ``mesh`` with one colour for all its faces."""
        self._meshes.append(mesh)
        self._colors.append(np.broadcast_to(np.asarray(color, float), (len(mesh.faces), 3)))

    def box(self, extents: Vec3, center: Vec3, color: Color) -> None:
        """Axis-aligned box of ``extents`` (x, y, z) centred at ``center``."""
        self.add(trimesh.creation.box(extents=extents, transform=_translation(center)), color)

    def revolve_y(self, profile: list[tuple[float, float]], color: Color) -> None:
        """Surface of revolution about the +y axis of a path of (radius, height) points."""
        mesh = trimesh.creation.revolve(np.asarray(profile, float), sections=_SECTIONS)
        # revolve() turns about +z; (x, y, z) -> (x, z, -y) takes +z to +y and keeps the
        # 32 vertex azimuths on multiples of 2 pi / 32 about the new axis.
        mesh.apply_transform(_R_X_MINUS_90)
        self.add(mesh, color)

    def cylinder(
        self,
        radius: float,
        height: float,
        center: Vec3,
        axis: str,
        color: Color,
        sections: int = 16,
    ) -> None:
        """Closed cylinder along ``axis`` ('x', 'y' or 'z') centred at ``center``."""
        mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
        mesh.apply_transform(_translation(center) @ _AXIS_FROM_Z[axis])
        self.add(mesh, color)

    def ellipsoid(self, radii: Vec3, center: Vec3, color: Color, subdivisions: int = 2) -> None:
        """Axis-aligned ellipsoid (a scaled icosphere) centred at ``center``."""
        mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
        mesh.apply_transform(_translation(center) @ np.diag([*radii, 1.0]))
        self.add(mesh, color)

    def torus(self, major: float, minor: float, center: Vec3, axis: str, color: Color) -> None:
        """Torus whose ring lies in the plane normal to ``axis``."""
        mesh = trimesh.creation.torus(major, minor, major_sections=20, minor_sections=8)
        mesh.apply_transform(_translation(center) @ _AXIS_FROM_Z[axis])
        self.add(mesh, color)

    def build(self, category: str) -> ProceduralMesh:
        """Merge the parts, centre the bounding box at the origin and scale its diagonal to 1."""
        offsets = np.cumsum([0] + [len(m.vertices) for m in self._meshes])
        vertices = np.concatenate([m.vertices for m in self._meshes])
        faces = np.concatenate([m.faces + o for m, o in zip(self._meshes, offsets, strict=False)])
        lo, hi = vertices.min(0), vertices.max(0)
        vertices = (vertices - (lo + hi) / 2) / np.linalg.norm(hi - lo)
        return ProceduralMesh(
            vertices=vertices.astype(np.float64),
            faces=faces.astype(np.int64),
            face_colors=np.concatenate(self._colors).astype(np.float64),
            category=category,
        )


def _translation(center: Vec3) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = center
    return T


_R_X_MINUS_90 = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)
_AXIS_FROM_Z = {
    "z": np.eye(4),
    "y": _R_X_MINUS_90,
    "x": np.array([[0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]], float),
}


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v))


def _paint(
    rng: np.random.Generator,
    s: tuple[float, float] = (0.5, 0.9),
    v: tuple[float, float] = (0.45, 0.9),
) -> np.ndarray:
    """A random saturated body colour."""
    return _hsv(rng.random(), rng.uniform(*s), rng.uniform(*v))


def _wood(rng: np.random.Generator) -> np.ndarray:
    return _hsv(rng.uniform(0.05, 0.11), rng.uniform(0.45, 0.75), rng.uniform(0.35, 0.7))


def _shade(color: Color, factor: float) -> np.ndarray:
    return np.clip(np.asarray(color) * factor, 0.0, 1.0)


def _car(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    L, W = rng.uniform(3.6, 4.8), rng.uniform(1.6, 2.0)
    rw, hb = rng.uniform(0.3, 0.4), rng.uniform(0.5, 0.75)
    body = _paint(rng)
    y0 = 0.6 * rw
    p.box((W, hb, L), (0, y0 + hb / 2, 0), body)
    Lc, hc = rng.uniform(0.4, 0.55) * L, rng.uniform(0.4, 0.55)
    zc = -rng.uniform(0.0, 0.12) * L
    yc = y0 + hb + hc / 2
    p.box((0.86 * W, hc, Lc), (0, yc, zc), _shade(body, 0.9))
    p.box((0.88 * W, 0.6 * hc, 0.8 * Lc), (0, yc + 0.05 * hc, zc), _GLASS_SIDE)
    p.box((0.76 * W, 0.66 * hc, 0.04), (0, yc + 0.04 * hc, zc + Lc / 2), _GLASS_FRONT)
    p.box((0.76 * W, 0.6 * hc, 0.04), (0, yc + 0.06 * hc, zc - Lc / 2), _GLASS_REAR)
    yl = y0 + 0.68 * hb
    for sx in (-1, 1):
        p.box((0.28 * W, 0.24 * hb, 0.06), (sx * 0.32 * W, yl, L / 2), _HEADLIGHT)
        p.box((0.26 * W, 0.2 * hb, 0.06), (sx * 0.33 * W, yl, -L / 2), _TAILLIGHT)
        for sz in (-1, 1):
            p.cylinder(rw, 0.26, (sx * (W / 2 - 0.12), rw, sz * (L / 2 - 1.3 * rw)), "x", _TYRE)
    p.box((0.38 * W, 0.3 * hb, 0.05), (0, y0 + 0.42 * hb, L / 2), _GRILLE)
    p.box((W * 1.02, 0.16 * hb, 0.1), (0, y0 + 0.1 * hb, L / 2), _CHASSIS)
    return p


def _truck(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    W, rw = rng.uniform(2.0, 2.4), rng.uniform(0.42, 0.52)
    Lcab, Hcab = rng.uniform(1.5, 1.9), rng.uniform(1.7, 2.2)
    Lbox, Hbox = rng.uniform(3.5, 5.0), rng.uniform(2.2, 2.8)
    cab, cargo = _paint(rng), _hsv(rng.random(), rng.uniform(0.0, 0.3), rng.uniform(0.75, 0.95))
    y0, gap = 1.3 * rw, 0.15
    L = Lcab + gap + Lbox
    zf = L / 2
    zcab = zf - Lcab / 2
    zbox = -L / 2 + Lbox / 2
    p.box((W * 0.9, 0.35, L), (0, rw + 0.1, 0), _CHASSIS)
    p.box((W, Hcab, Lcab), (0, y0 + Hcab / 2, zcab), cab)
    p.box((W * 1.02, Hbox, Lbox), (0, y0 + Hbox / 2, zbox), cargo)
    p.box((0.84 * W, 0.4 * Hcab, 0.05), (0, y0 + 0.72 * Hcab, zf), _GLASS_FRONT)
    p.box(
        (W * 1.03, 0.32 * Hcab, 0.55 * Lcab), (0, y0 + 0.72 * Hcab, zcab - 0.05 * Lcab), _GLASS_SIDE
    )
    p.box((0.5 * W, 0.25 * Hcab, 0.05), (0, y0 + 0.25 * Hcab, zf), _GRILLE)
    # Rear doors: darker panel with a seam, so the back reads differently from the front.
    p.box((0.92 * W, 0.9 * Hbox, 0.05), (0, y0 + Hbox / 2, -L / 2), _shade(cargo, 0.6))
    p.box((0.04, 0.9 * Hbox, 0.07), (0, y0 + Hbox / 2, -L / 2), _CHASSIS)
    for sx in (-1, 1):
        p.box((0.18 * W, 0.1 * Hcab, 0.06), (sx * 0.36 * W, y0 + 0.25 * Hcab, zf), _HEADLIGHT)
        p.box((0.12 * W, 0.1 * Hbox, 0.08), (sx * 0.42 * W, y0 + 0.1 * Hbox, -L / 2), _TAILLIGHT)
        for z in (zcab, zbox - 0.25 * Lbox, zbox - 0.25 * Lbox + 2.3 * rw):
            p.cylinder(rw, 0.3, (sx * (W / 2 - 0.12), rw, z), "x", _TYRE)
    return p


def _chair(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    w, d, hs = rng.uniform(0.8, 1.0), rng.uniform(0.8, 1.0), rng.uniform(0.8, 1.0)
    th, leg, hb = 0.08, rng.uniform(0.06, 0.09), rng.uniform(0.7, 1.0)
    frame, cushion = _wood(rng), _paint(rng, v=(0.6, 0.95))
    for sx in (-1, 1):
        for sz in (-1, 1):
            p.box((leg, hs, leg), (sx * (w / 2 - leg / 2), hs / 2, sz * (d / 2 - leg / 2)), frame)
    p.box((w, th, d), (0, hs + th / 2, 0), frame)
    p.box((0.92 * w, 0.05, 0.9 * d), (0, hs + th + 0.025, 0.03 * d), cushion)
    p.box((w, hb, 0.07), (0, hs + th + hb / 2, -d / 2 + 0.035), frame)
    p.box((0.8 * w, 0.75 * hb, 0.04), (0, hs + th + 0.55 * hb, -d / 2 + 0.09), cushion)
    return p


def _sofa(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    W, D = rng.uniform(1.8, 2.6), rng.uniform(0.8, 1.0)
    hbase, hback, arm = 0.4, rng.uniform(0.45, 0.7), rng.uniform(0.16, 0.24)
    fabric = _paint(rng, s=(0.3, 0.8), v=(0.4, 0.8))
    light, dark = _shade(fabric, 1.35), _shade(fabric, 0.55)
    y0 = 0.12
    for sx in (-1, 1):
        for sz in (-1, 1):
            p.box((0.06, y0, 0.06), (sx * (W / 2 - 0.1), y0 / 2, sz * (D / 2 - 0.1)), _CHASSIS)
    p.box((W, hbase, D), (0, y0 + hbase / 2, 0), fabric)
    p.box((W, hback, 0.22), (0, y0 + hbase + hback / 2, -D / 2 + 0.11), fabric)
    p.box((W * 0.98, hbase + hback * 0.95, 0.04), (0, y0 + (hbase + hback) / 2, -D / 2), dark)
    n = int(rng.integers(2, 4))
    cw = (W - 2 * arm) / n
    for i in range(n):
        x = -W / 2 + arm + cw * (i + 0.5)
        p.box((cw * 0.94, 0.14, D - 0.26), (x, y0 + hbase + 0.07, 0.11), light)
        p.box(
            (cw * 0.94, hback * 0.7, 0.12),
            (x, y0 + hbase + 0.14 + hback * 0.35, -D / 2 + 0.28),
            light,
        )
    for sx in (-1, 1):
        p.box((arm, hbase + 0.3, D), (sx * (W / 2 - arm / 2), y0 + (hbase + 0.3) / 2, 0), fabric)
    return p


def _mug(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    R, H, th = rng.uniform(0.35, 0.5), rng.uniform(0.8, 1.2), 0.05
    ceramic, inside = _paint(rng, s=(0.2, 0.9), v=(0.5, 0.95)), (0.28, 0.16, 0.08)
    y = -H / 2
    p.revolve_y([(0.0, y), (R, y)], _shade(ceramic, 0.8))
    p.revolve_y([(R, y), (R, y + H)], ceramic)
    p.revolve_y([(R, y + H), (R - th, y + H)], _shade(ceramic, 1.15))
    p.revolve_y([(R - th, y + H), (R - th, y + 0.25 * H)], _shade(ceramic, 0.7))
    p.revolve_y([(R - th, y + 0.25 * H), (0.0, y + 0.25 * H)], inside)
    major = rng.uniform(0.22, 0.3) * H
    p.torus(
        major, rng.uniform(0.045, 0.06), (R + 0.45 * major, 0.0, 0.0), "z", _shade(ceramic, 0.85)
    )
    # Logo on the front (+z): white plate with a red centre.
    p.box((0.9 * R, 0.38 * H, 0.06), (0, 0.05 * H, R - 0.01), (0.96, 0.96, 0.96))
    p.box((0.5 * R, 0.2 * H, 0.08), (0, 0.05 * H, R), (0.85, 0.1, 0.12))
    return p


def _airplane(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    rf, Lf = rng.uniform(0.25, 0.35), rng.uniform(4.0, 5.0)
    span, chord = rng.uniform(3.5, 4.5), rng.uniform(0.6, 0.8)
    hull = _hsv(rng.random(), rng.uniform(0.0, 0.15), rng.uniform(0.85, 0.97))
    livery = _paint(rng)
    p.cylinder(rf, Lf, (0, 0, 0), "z", hull)
    p.ellipsoid((rf, rf, 2.2 * rf), (0, 0, Lf / 2), (0.22, 0.22, 0.25))
    p.ellipsoid((rf, rf, 3.0 * rf), (0, 0.1 * rf, -Lf / 2), hull)
    p.box((1.0 * rf, 0.35 * rf, 0.6 * rf), (0, 0.75 * rf, Lf / 2 + 0.4 * rf), _GLASS_REAR)
    p.box((2.04 * rf, 0.25 * rf, 0.75 * Lf), (0, 0.1 * rf, 0.0), livery)
    p.box((span, 0.08, chord), (0, -0.4 * rf, 0.08 * Lf), hull)
    p.box((0.4 * span, 0.06, 0.6 * chord), (0, 0.2 * rf, -Lf / 2 - 0.5 * rf), hull)
    p.box((0.06, rng.uniform(0.8, 1.1), 0.8 * chord), (0, rf + 0.4, -Lf / 2 - 0.3 * rf), livery)
    for sx in (-1, 1):
        p.cylinder(
            0.45 * rf,
            0.8 * chord,
            (sx * 0.3 * span, -0.9 * rf, 0.08 * Lf + 0.15),
            "z",
            (0.55, 0.56, 0.6),
        )
        p.box((0.05, 0.06, 0.1), (sx * span / 2, -0.4 * rf, 0.08 * Lf + chord / 2), _TAILLIGHT)
    return p


def _teapot(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    R, sq = rng.uniform(0.5, 0.6), rng.uniform(0.7, 0.9)
    china, accent = _paint(rng, s=(0.2, 0.7), v=(0.6, 0.95)), _paint(rng, v=(0.3, 0.6))
    p.ellipsoid((R, sq * R, R), (0, 0, 0), china)
    p.cylinder(0.45 * R, 0.08, (0, sq * R - 0.02, 0), "y", accent, sections=_SECTIONS)
    p.ellipsoid((0.1, 0.08, 0.1), (0, sq * R + 0.08, 0), accent, subdivisions=1)
    p.cylinder(0.55 * R, 0.06, (0, -sq * R + 0.03, 0), "y", _shade(china, 0.7), sections=_SECTIONS)
    # Spout at the front, tilted up by ~45 deg.
    ls = rng.uniform(0.55, 0.75)
    spout = trimesh.creation.cylinder(radius=0.09, height=ls, sections=12)
    tilt = trimesh.transformations.rotation_matrix(-np.pi / 4, (1, 0, 0))
    spout.apply_transform(_translation((0, 0.1, R + 0.2 * ls)) @ tilt)
    p.add(spout, china)
    p.ellipsoid((0.09, 0.05, 0.09), (0, 0.1 + 0.36 * ls, R + 0.55 * ls), accent, subdivisions=1)
    p.torus(0.3 * R, 0.05, (0, 0.05, -R - 0.05), "x", accent)
    p.ellipsoid((0.22 * R, 0.22 * R, 0.05), (0, -0.15 * R, 0.97 * R), accent, subdivisions=1)
    return p


def _bottle(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    Rb, Hb = rng.uniform(0.25, 0.35), rng.uniform(1.0, 1.5)
    Hs, Rn, Hn = rng.uniform(0.2, 0.35), rng.uniform(0.09, 0.13), rng.uniform(0.25, 0.45)
    glass = [(0.15, 0.45, 0.2), (0.45, 0.25, 0.08), (0.2, 0.35, 0.65), (0.75, 0.82, 0.85)][
        int(rng.integers(4))
    ]
    glass = _shade(glass, rng.uniform(0.85, 1.15))
    p.revolve_y([(0.0, 0.0), (Rb, 0.0)], _shade(glass, 0.6))
    p.revolve_y([(Rb, 0.0), (Rb, Hb)], glass)
    p.revolve_y([(Rb, Hb), (Rn, Hb + Hs)], _shade(glass, 1.1))
    p.revolve_y([(Rn, Hb + Hs), (Rn, Hb + Hs + Hn)], glass)
    cap = _paint(rng)
    top = Hb + Hs + Hn
    p.revolve_y([(Rn * 1.15, top - 0.02), (Rn * 1.15, top + 0.1), (0.0, top + 0.1)], cap)
    label = _paint(rng, v=(0.7, 1.0))
    p.revolve_y([(Rb * 1.02, 0.3 * Hb), (Rb * 1.02, 0.75 * Hb)], label)
    p.revolve_y([(Rb * 1.03, 0.45 * Hb), (Rb * 1.03, 0.55 * Hb)], _shade(label, 0.45))
    return p


def _bench(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    L, hs = rng.uniform(1.6, 2.2), rng.uniform(0.42, 0.5)
    n, slat, gap, th = int(rng.integers(2, 4)), rng.uniform(0.11, 0.14), 0.03, 0.05
    D = n * slat + (n - 1) * gap
    wood, metal = _wood(rng), _shade(_paint(rng, s=(0.0, 0.4), v=(0.2, 0.4)), 1.0)
    for i in range(n):
        z = -D / 2 + slat / 2 + i * (slat + gap)
        p.box((L, th, slat), (0, hs - th / 2, z), wood)
    for sx in (-1, 1):
        x = sx * (L / 2 - 0.15)
        p.box((0.06, hs - th, D + 0.06), (x, (hs - th) / 2, 0), metal)
        p.box((0.1, 0.05, D + 0.1), (x, 0.025, 0), metal)
    p.box((L - 0.3, 0.05, 0.05), (0, 0.3 * hs, 0), metal)
    return p


def _table(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    s, h = rng.uniform(1.0, 1.6), rng.uniform(0.6, 0.8)
    th, leg = rng.uniform(0.05, 0.08), rng.uniform(0.06, 0.1)
    top, legs = _wood(rng), _paint(rng, s=(0.0, 0.5), v=(0.15, 0.5))
    round_top = bool(rng.random() < 0.4)
    if round_top:
        p.revolve_y([(0.0, h - th), (s / 2, h - th), (s / 2, h), (0.0, h)], top)
        p.revolve_y([(0.0, h + 0.005), (0.25 * s, h + 0.005)], _shade(top, 0.7))
        a = 0.3 * s
    else:
        p.box((s, th, s), (0, h - th / 2, 0), top)
        p.box((0.5 * s, 0.01, 0.5 * s), (0, h + 0.004, 0), _shade(top, 0.7))
        a = s / 2 - 0.08
    for sx in (-1, 1):
        for sz in (-1, 1):
            p.box((leg, h - th, leg), (sx * a, (h - th) / 2, sz * a), legs)
        # Apron: the same bar along x (at z = +-a) and along z (at x = +-a).
        p.box((2 * a, 0.08, 0.03), (0, h - th - 0.04, sx * a), legs)
        p.box((0.03, 0.08, 2 * a), (sx * a, h - th - 0.04, 0), legs)
    return p


_BUILDERS: dict[str, Callable[[np.random.Generator], _Parts]] = {
    "car": _car,
    "truck": _truck,
    "chair": _chair,
    "sofa": _sofa,
    "mug": _mug,
    "airplane": _airplane,
    "teapot": _teapot,
    "bottle": _bottle,
    "bench": _bench,
    "table": _table,
}


def make_instance(category: str, rng: np.random.Generator) -> ProceduralMesh:
    """Build one random instance of ``category`` in its canonical object frame.

    Args:
        category: one of :data:`CATEGORIES`.
        rng: source of the instance's proportions and colours.

    Returns:
        The merged mesh, bounding box centred at the origin with diagonal 1.

    Raises:
        KeyError: unknown category.
    """
    if category not in _BUILDERS:
        raise KeyError(f"unknown category {category!r}; known: {', '.join(CATEGORIES)}")
    return _BUILDERS[category](rng).build(category)
