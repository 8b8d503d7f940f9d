"""Procedural object categories built from coloured parts, for the synthetic world.

Every instance is one triangle mesh with a colour per face, in its **canonical object frame**:

- ``+y`` is up, ``+z`` is the object's front (the way a car, van or bus drives, the way a
  chair's, stool's or sofa's seat faces, an airplane's or helicopter's nose, a teapot's, jug's
  or kettle's spout, a desk's or cabinet's drawers and doors, the side of a mug that carries its
  logo), so ``+x = y x z`` is the object's own left (the viewer's right when looking at the
  front). A mug's handle points to ``+x``; a teapot's, kettle's and jug's handle to ``-z``.
- The mesh is centred at the centre of its axis-aligned bounding box, and scaled so that box has
  diagonal 1 (the canonical cube's diagonal).

Instances vary in proportions and colours. Categories share a vocabulary of parts, each with
the same appearance cue wherever it appears (dark tyres; light front windscreens, blue side
glass, dark rear windows; yellow-white headlights and red tail lights; dark grilles; seats
whose cushions are lighter than their frames and sit towards the front; backrests behind the
seat; armrests; legs, rails and aprons; handles, spouts, lids with knobs, necks; wings, tail
fins and rotors; the mug's white-and-red logo on its front), so appearance tells front from
back even where the silhouette does not, and a new category made of known parts looks familiar.
Symmetric categories are symmetric in shape *and* colour: continuous about the up axis (up to
the 32-fold tessellation: ``bottle``, ``can``, ``lamp``, ``vase``), under ``R_y(180 deg)``
(``bench``, ``coffee_table``, ``pail``) and under ``R_y(90 deg)`` (``table``, ``drone``,
``stool``).

Worlds (:data:`WORLDS`) name the categories a dataset is generated from and the held-out ones
among them: ``demo``, the ten categories of the CPU demo (truck and sofa held out), and
``transfer``, 22 training categories and 5 held-out ones that recombine their parts (a van
between car, truck and bus; a stool between chair and table; a jug between mug, teapot and
kettle; a watering can between pail, kettle and teapot; a vase between bottle, can and lamp).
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
    "WORLDS",
    "ProceduralMesh",
    "World",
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
    # The transfer world's other training categories.
    "bus": 1,
    "helicopter": 1,
    "armchair": 1,
    "office_chair": 1,
    "desk": 1,
    "kettle": 1,
    "cabinet": 1,
    "can": 0,
    "lamp": 0,
    "coffee_table": 2,
    "pail": 2,
    "drone": 4,
    # The transfer world's held-out categories.
    "van": 1,
    "jug": 1,
    "watering_can": 1,
    "vase": 0,
    "stool": 4,
}
CATEGORIES: tuple[str, ...] = tuple(SYMMETRY)
ASYMMETRIC_CATEGORIES: tuple[str, ...] = tuple(c for c, s in SYMMETRY.items() if s == 1)
SYMMETRIC_CATEGORIES: tuple[str, ...] = tuple(c for c, s in SYMMETRY.items() if s != 1)


class World(NamedTuple):
    """The categories a synthetic dataset is generated from.

    Attributes:
        name: the world's name (a key of :data:`WORLDS`).
        categories: every generated category, in the round-robin order of
            :func:`lightning_canon.data.synthetic.plan_sequences` (held-out ones included).
        heldout: the held-out categories (their sequences form the ``heldout`` split).
    """

    name: str
    categories: tuple[str, ...]
    heldout: tuple[str, ...]

    @property
    def training(self) -> tuple[str, ...]:
        """The training categories, in order (the data-scale rows train on the first ``n``)."""
        return tuple(c for c in self.categories if c not in self.heldout)


# Training categories of the transfer world, families interleaved so that the first n of them
# span as many families (vehicles, seating, containers, tables, aircraft, ...) as n allows.
_TRANSFER_TRAINING = (
    "car",
    "chair",
    "mug",
    "table",
    "airplane",
    "bus",
    "armchair",
    "kettle",
    "bottle",
    "bench",
    "truck",
    "sofa",
    "teapot",
    "desk",
    "helicopter",
    "can",
    "pail",
    "office_chair",
    "coffee_table",
    "cabinet",
    "drone",
    "lamp",
)
_TRANSFER_HELDOUT = ("van", "stool", "jug", "watering_can", "vase")

#: The worlds by name: ``demo`` (the CPU demo's ten categories, in :data:`SYMMETRY` order, truck
#: and sofa held out) and ``transfer`` (22 training categories, 5 held out).
WORLDS: dict[str, World] = {
    "demo": World("demo", CATEGORIES[:10], ("truck", "sofa")),
    "transfer": World("transfer", _TRANSFER_TRAINING + _TRANSFER_HELDOUT, _TRANSFER_HELDOUT),
}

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
_METAL = (0.55, 0.56, 0.6)
_SIGN = (0.98, 0.82, 0.25)
_INSIDE = (0.28, 0.16, 0.08)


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

    def revolve_y(
        self, profile: list[tuple[float, float]], color: Color, center: Vec3 | None = None
    ) -> None:
        """Surface of revolution about a vertical axis (through ``center``, default the +y
        axis) of a path of (radius, height) points."""
        mesh = trimesh.creation.revolve(np.asarray(profile, float), sections=_SECTIONS)
        # revolve() turns about +z; (x, y, z) -> (x, z, -y) takes +z to +y and keeps the
        # 32 vertex azimuths on multiples of 2 pi / 32 about the new axis.
        mesh.apply_transform(_R_X_MINUS_90)
        if center is not None:
            mesh.apply_transform(_translation(center))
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


# ----------------------------------------------------------------------------- shared parts
# The vocabulary the transfer world's categories are built from: one function per part, each
# with its appearance cue, so that the same part looks the same in every category.


def _tyres(p: _Parts, half_width: float, zs: tuple[float, ...], rw: float, width: float) -> None:
    """Dark tyres on axles along x at ``x = +-half_width``, one pair per ``z``."""
    for sx in (-1, 1):
        for z in zs:
            p.cylinder(rw, width, (sx * half_width, rw, z), "x", _TYRE)


def _light_pair(p: _Parts, x: float, y: float, z: float, w: float, h: float, color: Color) -> None:
    """Two lamps at ``(+-x, y, z)`` facing along z (headlights in front, tail lights behind)."""
    for sx in (-1, 1):
        p.box((w, h, 0.06), (sx * x, y, z), color)


def _pane(p: _Parts, w: float, h: float, y: float, z: float, color: Color) -> None:
    """A window pane (or grille, or panel) in the plane ``z``, centred on x = 0."""
    p.box((w, h, 0.04), (0, y, z), color)


def _legs(
    p: _Parts, hx: float, hz: float, height: float, thick: float, color: Color, y0: float = 0.0
) -> None:
    """Four square legs at ``(+-hx, +-hz)`` from ``y0`` up to ``y0 + height``."""
    for sx in (-1, 1):
        for sz in (-1, 1):
            p.box((thick, height, thick), (sx * hx, y0 + height / 2, sz * hz), color)


def _rails(p: _Parts, a: float, y: float, thick: float, color: Color) -> None:
    """A square of bars (apron, foot rails) at height ``y``: along x at ``z = +-a`` and along z
    at ``x = +-a``, the same bar four times (4-fold symmetric)."""
    for s in (-1, 1):
        p.box((2 * a, thick, thick), (0, y, s * a), color)
        p.box((thick, thick, 2 * a), (s * a, y, 0), color)


def _seat(p: _Parts, w: float, d: float, y: float, frame: Color, cushion: Color) -> float:
    """A seat board at height ``y`` with its lighter cushion shifted towards the front (+z).

    Returns:
        The height of the cushion's top.
    """
    p.box((w, 0.08, d), (0, y + 0.04, 0), frame)
    p.box((0.92 * w, 0.06, 0.9 * d), (0, y + 0.11, 0.03 * d), cushion)
    return y + 0.14


def _backrest(
    p: _Parts, w: float, h: float, y: float, z: float, frame: Color, cushion: Color
) -> None:
    """A backrest standing at ``z`` (behind the seat) from ``y``, its cushion facing +z."""
    p.box((w, h, 0.07), (0, y + h / 2, z), frame)
    p.box((0.8 * w, 0.75 * h, 0.04), (0, y + 0.55 * h, z + 0.055), cushion)


def _armrests(p: _Parts, x: float, y: float, d: float, h: float, color: Color) -> None:
    """Two armrests at ``x = +-x``, a bar of depth ``d`` at ``y + h`` on a front post."""
    for sx in (-1, 1):
        p.box((0.08, 0.05, d), (sx * x, y + h, 0), color)
        p.box((0.05, h, 0.05), (sx * x, y + h / 2, d / 2 - 0.04), color)


def _back_handle(p: _Parts, r: float, y: float, z: float, color: Color) -> None:
    """A loop handle in the y-z plane behind the body (at ``z < 0``), as a teapot's."""
    p.torus(r, 0.05, (0, y, z), "x", color)


def _spout(
    p: _Parts, radius: float, length: float, y: float, z: float, tilt: float, color: Color
) -> tuple[float, float]:
    """A spout leaving the body at ``(0, y, z)`` towards the front, tilted up by ``tilt``.

    Returns:
        ``(y, z)`` of its tip.
    """
    spout = trimesh.creation.cylinder(radius=radius, height=length, sections=12)
    rotation = trimesh.transformations.rotation_matrix(-(np.pi / 2 - tilt), (1, 0, 0))
    ty, tz = 0.5 * length * np.sin(tilt), 0.5 * length * np.cos(tilt)
    spout.apply_transform(_translation((0, y + ty, z + tz)) @ rotation)
    p.add(spout, color)
    return y + 2 * ty, z + 2 * tz


def _lid(p: _Parts, r: float, y: float, color: Color, knob: Color) -> None:
    """A flat lid of radius ``r`` resting at height ``y``, with a knob on top."""
    p.revolve_y([(0.0, y), (r, y), (r, y + 0.05), (0.0, y + 0.05)], color)
    p.revolve_y([(0.0, y + 0.05), (0.25 * r, y + 0.05), (0.2 * r, y + 0.12), (0.0, y + 0.12)], knob)


# ----------------------------------------------------------------------------- transfer world


def _bus(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    L, W, H = rng.uniform(9.0, 12.0), rng.uniform(2.4, 2.6), rng.uniform(2.8, 3.2)
    rw = rng.uniform(0.45, 0.55)
    body = _paint(rng)
    y0 = 0.6 * rw
    p.box((W, H, L), (0, y0 + H / 2, 0), body)
    _pane(p, 0.9 * W, 0.42 * H, y0 + 0.66 * H, L / 2, _GLASS_FRONT)
    _pane(p, 0.6 * W, 0.09 * H, y0 + 0.93 * H, L / 2, _SIGN)
    _pane(p, 0.7 * W, 0.3 * H, y0 + 0.7 * H, -L / 2, _GLASS_REAR)
    p.box((W * 1.02, 0.3 * H, 0.8 * L), (0, y0 + 0.68 * H, -0.06 * L), _GLASS_SIDE)
    _pane(p, 0.45 * W, 0.12 * H, y0 + 0.2 * H, L / 2, _GRILLE)
    _light_pair(p, 0.38 * W, y0 + 0.18 * H, L / 2, 0.14 * W, 0.07 * H, _HEADLIGHT)
    _light_pair(p, 0.4 * W, y0 + 0.2 * H, -L / 2, 0.1 * W, 0.1 * H, _TAILLIGHT)
    # The door on the kerb side (-x), towards the front.
    p.box((0.04, 0.72 * H, 0.09 * L), (-W / 2 - 0.01, y0 + 0.4 * H, 0.38 * L), _shade(body, 0.55))
    _tyres(p, W / 2 - 0.15, (0.32 * L, -0.3 * L), rw, 0.3)
    return p


def _helicopter(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    R, Lb = rng.uniform(0.6, 0.8), rng.uniform(2.2, 2.8)
    Lt, blade = rng.uniform(2.0, 2.6), rng.uniform(3.5, 4.5)
    body = _paint(rng)
    p.ellipsoid((R, R, Lb / 2), (0, 0, 0), body)
    p.ellipsoid((0.8 * R, 0.65 * R, 0.4 * Lb), (0, 0.12 * R, 0.2 * Lb), _GLASS_FRONT)
    p.cylinder(0.16 * R, Lt, (0, 0.2 * R, -Lb / 2 - Lt / 2 + 0.2), "z", body)
    z_tail = -Lb / 2 - Lt + 0.25
    p.box((0.05, 0.9 * R, 0.45 * R), (0, 0.55 * R, z_tail), _shade(body, 0.7))
    p.cylinder(0.45 * R, 0.03, (0.08, 0.6 * R, z_tail), "x", _CHASSIS)
    p.cylinder(0.06, 0.3, (0, R + 0.1, 0), "y", _CHASSIS)
    p.box((blade, 0.03, 0.16), (0, R + 0.26, 0), _CHASSIS)
    p.box((0.16, 0.03, blade), (0, R + 0.26, 0), _CHASSIS)
    for sx in (-1, 1):
        p.cylinder(0.05, 0.95 * Lb, (sx * 0.7 * R, -R - 0.25, 0), "z", _METAL)
        for sz in (-1, 1):
            p.box((0.04, 0.3, 0.04), (sx * 0.62 * R, -R - 0.1, sz * 0.25 * Lb), _METAL)
    p.box((0.15, 0.08, 0.06), (0, -0.55 * R, 0.47 * Lb), _HEADLIGHT)
    p.box((0.06, 0.08, 0.08), (0, 0.2 * R, z_tail - 0.25 * R), _TAILLIGHT)
    return p


def _drone(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    b, a, r = rng.uniform(0.35, 0.5), rng.uniform(0.7, 0.9), rng.uniform(0.25, 0.32)
    shell, rotor = _paint(rng), _paint(rng, s=(0.0, 0.3), v=(0.7, 0.95))
    p.box((b, 0.16, b), (0, 0, 0), shell)
    p.box((0.6 * b, 0.06, 0.6 * b), (0, 0.11, 0), _shade(shell, 0.6))
    p.box((2 * a, 0.05, 0.08), (0, 0, 0), _CHASSIS)
    p.box((0.08, 0.05, 2 * a), (0, 0, 0), _CHASSIS)
    for c in ((a, 0.0), (-a, 0.0), (0.0, a), (0.0, -a)):
        p.revolve_y([(0.0, 0.0), (0.06, 0.0), (0.06, 0.1), (0.0, 0.1)], _METAL, (c[0], 0.0, c[1]))
        p.revolve_y([(0.0, 0.11), (r, 0.11), (r, 0.13), (0.0, 0.13)], rotor, (c[0], 0.0, c[1]))
    for sx in (-1, 1):
        for sz in (-1, 1):
            p.box((0.04, 0.22, 0.04), (sx * 0.35 * b, -0.18, sz * 0.35 * b), _CHASSIS)
    return p


def _armchair(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    w, d, hs = rng.uniform(0.8, 1.0), rng.uniform(0.8, 0.95), rng.uniform(0.4, 0.5)
    hb, ha, leg = rng.uniform(0.45, 0.65), rng.uniform(0.2, 0.28), 0.07
    frame, fabric = _wood(rng), _paint(rng, s=(0.3, 0.8), v=(0.4, 0.8))
    _legs(p, w / 2 - leg, d / 2 - leg, 0.15, leg, frame)
    p.box((w, hs - 0.15, d), (0, 0.15 + (hs - 0.15) / 2, 0), fabric)
    top = _seat(p, w - 0.2, d - 0.1, hs, fabric, _shade(fabric, 1.35))
    _backrest(p, w, hb, top, -d / 2 + 0.05, fabric, _shade(fabric, 1.35))
    _armrests(p, w / 2 - 0.04, top - 0.05, d, ha, frame)
    return p


def _office_chair(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    w, d, r = rng.uniform(0.5, 0.6), rng.uniform(0.5, 0.6), rng.uniform(0.3, 0.36)
    hs, hb = rng.uniform(0.45, 0.55), rng.uniform(0.45, 0.6)
    shell, cushion = _CHASSIS, _paint(rng, s=(0.3, 0.9), v=(0.35, 0.8))
    p.box((2 * r, 0.04, 0.05), (0, 0.08, 0), shell)
    p.box((0.05, 0.04, 2 * r), (0, 0.08, 0), shell)
    for c in ((r, 0.0), (-r, 0.0), (0.0, r), (0.0, -r)):
        p.ellipsoid((0.035, 0.035, 0.035), (c[0], 0.035, c[1]), _TYRE, subdivisions=1)
    p.cylinder(0.03, hs - 0.1, (0, 0.1 + (hs - 0.1) / 2, 0), "y", _METAL)
    top = _seat(p, w, d, hs, shell, cushion)
    p.box((0.05, 0.2, 0.04), (0, top + 0.02, -d / 2 - 0.02), _METAL)
    _backrest(p, 0.9 * w, hb, top + 0.1, -d / 2 - 0.05, shell, cushion)
    _armrests(p, w / 2 + 0.02, top - 0.06, 0.6 * d, 0.22, shell)
    return p


def _desk(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    W, D, h = rng.uniform(1.2, 1.6), rng.uniform(0.6, 0.8), rng.uniform(0.7, 0.78)
    pw, th = rng.uniform(0.35, 0.45), 0.04
    top, body = _wood(rng), _paint(rng, s=(0.0, 0.4), v=(0.6, 0.9))
    p.box((W, th, D), (0, h - th / 2, 0), top)
    p.box((0.04, h - th, 0.95 * D), (W / 2 - 0.03, (h - th) / 2, 0), body)
    # The drawer pedestal on the right (-x), its drawers and handles facing the user (+z).
    xp = -W / 2 + pw / 2 + 0.01
    p.box((pw, h - th, 0.95 * D), (xp, (h - th) / 2, 0), body)
    n = int(rng.integers(2, 4))
    dh = (h - th - 0.08) / n
    for i in range(n):
        y = 0.06 + dh * (i + 0.5)
        p.box((0.9 * pw, 0.88 * dh, 0.03), (xp, y, 0.475 * D + 0.01), _shade(body, 1.15))
        p.box((0.35 * pw, 0.03, 0.04), (xp, y + 0.2 * dh, 0.475 * D + 0.03), _METAL)
    p.box((W - pw - 0.06, 0.4 * h, 0.03), (pw / 2 - 0.01, h - th - 0.2 * h, -0.4 * D), body)
    return p


def _kettle(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    R, H = rng.uniform(0.4, 0.5), rng.uniform(0.7, 0.95)
    body, trim = _paint(rng, s=(0.0, 0.6), v=(0.5, 0.95)), _CHASSIS
    p.revolve_y([(0.0, 0.0), (1.1 * R, 0.0), (1.1 * R, 0.08), (0.0, 0.08)], trim)
    p.revolve_y([(0.0, 0.08), (R, 0.08), (0.85 * R, H), (0.0, H)], body)
    _lid(p, 0.6 * R, H, trim, trim)
    _spout(p, 0.07, rng.uniform(0.35, 0.45), 0.75 * H, 0.85 * R, np.pi / 4, body)
    _back_handle(p, 0.3 * H, 0.55 * H, -0.95 * R, trim)
    p.box((0.1, 0.05, 0.05), (0, 0.04, 1.1 * R), _HEADLIGHT)
    return p


def _cabinet(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    W, H, D = rng.uniform(0.8, 1.2), rng.uniform(1.6, 2.0), rng.uniform(0.4, 0.6)
    body = _wood(rng) if rng.random() < 0.5 else _paint(rng, s=(0.1, 0.5), v=(0.5, 0.9))
    p.box((W, 0.1, D), (0, 0.05, 0), _CHASSIS)
    p.box((W, H - 0.1, D), (0, 0.1 + (H - 0.1) / 2, 0), body)
    p.box((1.04 * W, 0.05, 1.05 * D), (0, H + 0.025, 0.0), _shade(body, 0.8))
    p.box((0.98 * W, H - 0.15, 0.03), (0, 0.1 + (H - 0.1) / 2, -D / 2), _shade(body, 0.5))
    for sx in (-1, 1):
        p.box(
            (W / 2 - 0.03, 0.88 * (H - 0.1), 0.03),
            (sx * W / 4, 0.1 + 0.47 * H, D / 2),
            _shade(body, 1.15),
        )
        p.box((0.03, 0.2, 0.04), (sx * 0.06, 0.1 + 0.5 * H, D / 2 + 0.03), _METAL)
    return p


def _can(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    R, H = rng.uniform(0.3, 0.4), rng.uniform(0.8, 1.3)
    label = _paint(rng)
    p.revolve_y([(0.0, 0.0), (0.9 * R, 0.0), (R, 0.05)], _METAL)
    p.revolve_y([(R, 0.05), (R, H - 0.05)], label)
    p.revolve_y([(R * 1.01, 0.4 * H), (R * 1.01, 0.6 * H)], _shade(label, 0.45))
    p.revolve_y([(R, H - 0.05), (0.95 * R, H), (0.9 * R, H - 0.02), (0.0, H - 0.02)], _METAL)
    return p


def _lamp(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    Rb, Hp, Rs = rng.uniform(0.2, 0.3), rng.uniform(0.7, 1.1), rng.uniform(0.3, 0.45)
    Hs, metal, shade = (
        rng.uniform(0.3, 0.45),
        _paint(rng, s=(0.0, 0.4), v=(0.2, 0.6)),
        _paint(rng, s=(0.1, 0.5), v=(0.8, 1.0)),
    )
    p.revolve_y([(0.0, 0.0), (Rb, 0.0), (Rb, 0.05), (0.2 * Rb, 0.08), (0.0, 0.08)], metal)
    p.revolve_y([(0.025, 0.08), (0.025, Hp)], metal)
    p.revolve_y([(Rs, Hp - 0.1), (0.55 * Rs, Hp - 0.1 + Hs)], shade)
    p.revolve_y([(0.97 * Rs, Hp - 0.1), (0.53 * Rs, Hp - 0.1 + Hs)], _shade(shade, 0.6))
    return p


def _coffee_table(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    L, D, h = rng.uniform(1.1, 1.5), rng.uniform(0.5, 0.7), rng.uniform(0.35, 0.45)
    th, leg = 0.05, rng.uniform(0.05, 0.07)
    top, legs = _wood(rng), _paint(rng, s=(0.0, 0.5), v=(0.15, 0.5))
    p.box((L, th, D), (0, h - th / 2, 0), top)
    p.box((0.6 * L, 0.01, 0.5 * D), (0, h + 0.004, 0), _shade(top, 0.7))
    _legs(p, L / 2 - 0.06, D / 2 - 0.06, h - th, leg, legs)
    p.box((L - 0.1, 0.03, D - 0.1), (0, 0.3 * h, 0), _shade(top, 0.85))
    return p


def _pail(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    R, H, hh = rng.uniform(0.35, 0.45), rng.uniform(0.6, 0.8), rng.uniform(0.25, 0.35)
    body = _paint(rng)
    p.revolve_y([(0.0, 0.0), (0.8 * R, 0.0)], _shade(body, 0.7))
    p.revolve_y([(0.8 * R, 0.0), (R, H)], body)
    p.revolve_y([(R, H), (0.95 * R, H)], _shade(body, 1.2))
    p.revolve_y([(0.95 * R, H), (0.78 * R, 0.1)], _INSIDE)
    # A bail handle across the top, in the x-y plane: 2-fold about +y.
    for sx in (-1, 1):
        p.box((0.03, hh, 0.03), (sx * R, H + hh / 2 - 0.05, 0), _METAL)
    p.box((2 * R, 0.03, 0.03), (0, H + hh - 0.05, 0), _METAL)
    p.box((0.4 * R, 0.06, 0.06), (0, H + hh - 0.05, 0), _CHASSIS)
    return p


# ----------------------------------------------------------------------------- held out


def _van(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    L, W, H = rng.uniform(4.6, 5.4), rng.uniform(1.8, 2.0), rng.uniform(1.7, 2.1)
    rw, Lh = rng.uniform(0.32, 0.4), rng.uniform(0.15, 0.2)
    body = _paint(rng)
    y0 = 0.6 * rw
    Lbox = (1 - Lh) * L
    zbox = -L / 2 + Lbox / 2
    p.box((W, H, Lbox), (0, y0 + H / 2, zbox), body)
    p.box((W, 0.45 * H, Lh * L), (0, y0 + 0.225 * H, L / 2 - Lh * L / 2), body)
    zw = zbox + Lbox / 2
    _pane(p, 0.84 * W, 0.38 * H, y0 + 0.7 * H, zw, _GLASS_FRONT)
    p.box((W * 1.02, 0.3 * H, 0.22 * Lbox), (0, y0 + 0.7 * H, zw - 0.13 * Lbox), _GLASS_SIDE)
    _pane(p, 0.4 * W, 0.18 * H, y0 + 0.22 * H, L / 2, _GRILLE)
    _light_pair(p, 0.34 * W, y0 + 0.3 * H, L / 2, 0.2 * W, 0.08 * H, _HEADLIGHT)
    # Rear doors as on the truck: a darker panel with a seam.
    _pane(p, 0.92 * W, 0.85 * H, y0 + H / 2, -L / 2, _shade(body, 0.6))
    p.box((0.04, 0.85 * H, 0.07), (0, y0 + H / 2, -L / 2), _CHASSIS)
    _light_pair(p, 0.44 * W, y0 + 0.3 * H, -L / 2, 0.08 * W, 0.12 * H, _TAILLIGHT)
    p.box((W * 1.02, 0.08 * H, 0.1), (0, y0 + 0.05 * H, L / 2), _CHASSIS)
    _tyres(p, W / 2 - 0.12, (L / 2 - 1.6 * rw, -L / 2 + 1.5 * rw), rw, 0.26)
    return p


def _stool(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    s, h = rng.uniform(0.35, 0.5), rng.uniform(0.5, 0.75)
    leg = rng.uniform(0.04, 0.06)
    frame, cushion = _wood(rng), _paint(rng, v=(0.6, 0.95))
    p.box((s, 0.05, s), (0, h - 0.025, 0), frame)
    p.box((0.85 * s, 0.06, 0.85 * s), (0, h + 0.03, 0), cushion)
    a = s / 2 - leg / 2
    _legs(p, a, a, h - 0.05, leg, frame)
    _rails(p, a, 0.3 * h, 0.03, frame)
    return p


def _jug(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    R, H = rng.uniform(0.3, 0.4), rng.uniform(0.9, 1.2)
    ceramic = _paint(rng, s=(0.2, 0.9), v=(0.5, 0.95))
    p.revolve_y([(0.0, 0.0), (0.9 * R, 0.0)], _shade(ceramic, 0.8))
    p.revolve_y([(0.9 * R, 0.0), (1.1 * R, 0.4 * H), (0.85 * R, H)], ceramic)
    p.revolve_y([(0.85 * R, H), (0.78 * R, H)], _shade(ceramic, 1.15))
    p.revolve_y([(0.78 * R, H), (0.0, H - 0.15)], _INSIDE)
    _spout(p, 0.06, 0.22, H - 0.12, 0.8 * R, np.pi / 5, ceramic)
    _back_handle(p, 0.28 * H, 0.55 * H, -1.0 * R, _shade(ceramic, 0.85))
    return p


def _watering_can(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    R, H = rng.uniform(0.35, 0.45), rng.uniform(0.5, 0.7)
    body = _paint(rng)
    p.revolve_y([(0.0, 0.0), (R, 0.0)], _shade(body, 0.7))
    p.revolve_y([(R, 0.0), (R, H)], body)
    p.revolve_y([(R, H), (0.0, H)], _shade(body, 1.15))
    y, z = _spout(p, 0.04, rng.uniform(0.7, 0.9), 0.15 * H, 0.9 * R, np.pi / 4, body)
    p.cylinder(0.1, 0.04, (0, y, z), "z", _METAL)
    p.revolve_y([(0.0, H), (0.3 * R, H), (0.3 * R, H + 0.04), (0.0, H + 0.04)], _INSIDE)
    # A carrying arch over the top, front to back, and the loop handle behind.
    for zz in (-0.6 * R, 0.2 * R):
        p.box((0.04, 0.25, 0.04), (0, H + 0.12, zz), _shade(body, 0.8))
    p.box((0.04, 0.04, 0.8 * R + 0.04), (0, H + 0.25, -0.2 * R), _shade(body, 0.8))
    _back_handle(p, 0.25 * H, 0.5 * H, -1.0 * R, _shade(body, 0.8))
    return p


def _vase(rng: np.random.Generator) -> _Parts:
    p = _Parts()
    Rb, Hb = rng.uniform(0.3, 0.4), rng.uniform(0.6, 0.9)
    Rn, Hn = rng.uniform(0.1, 0.15), rng.uniform(0.25, 0.4)
    glaze, band = _paint(rng, s=(0.2, 0.8), v=(0.4, 0.9)), _paint(rng, v=(0.3, 0.6))
    p.revolve_y([(0.0, 0.0), (0.6 * Rb, 0.0), (0.6 * Rb, 0.05)], _shade(glaze, 0.7))
    p.revolve_y([(0.6 * Rb, 0.05), (Rb, 0.4 * Hb), (0.8 * Rb, 0.8 * Hb), (Rn, Hb)], glaze)
    p.revolve_y([(Rb * 1.02, 0.35 * Hb), (Rb * 1.02, 0.45 * Hb)], band)
    p.revolve_y([(Rn, Hb), (Rn, Hb + Hn), (1.5 * Rn, Hb + Hn + 0.06)], glaze)
    p.revolve_y([(1.5 * Rn, Hb + Hn + 0.06), (0.9 * Rn, Hb + Hn)], _INSIDE)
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
    "bus": _bus,
    "helicopter": _helicopter,
    "armchair": _armchair,
    "office_chair": _office_chair,
    "desk": _desk,
    "kettle": _kettle,
    "cabinet": _cabinet,
    "can": _can,
    "lamp": _lamp,
    "coffee_table": _coffee_table,
    "pail": _pail,
    "drone": _drone,
    "van": _van,
    "jug": _jug,
    "watering_can": _watering_can,
    "vase": _vase,
    "stool": _stool,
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
