"""The one definition of a training/evaluation shard sample and of a training batch.

Every writer (``data_prep.synthetic``, ``data_prep.uco3d``, ``data_prep.benchmarks``) and every
reader (``lightning_canon.data``) imports this module; nothing else spells a key.

A **shard sample** is one *sequence group*: ``V`` views of one object-centric sequence, stored in
a webdataset tar as members sharing the sample key (``<sequence_id>_<group>``; no dots):

=====================  ===========================  ============================================
member                 decoded as                   meaning
=====================  ===========================  ============================================
``meta.json``          dict                         :class:`SequenceMeta` fields
``{v:02d}.rgb.jpg``    uint8 (H, W, 3) RGB          view ``v`` (object-centred, with margin)
``{v:02d}.mask.png``   uint8 (H, W), 0/255          object mask of view ``v`` (imperfect)
``{v:02d}.valid.png``  uint8 (H, W), 0/255          pixels holding real image content
``k.npy``              float32 (V, 3, 3)            pixel intrinsics of the stored image
``r_cam_seq.npy``      float32 (V, 3, 3)            world(sequence)-to-camera rotation
``t_cam_seq.npy``      float32 (V, 3)               world(sequence)-to-camera translation
``points.npy``         float32 (P, 3)               sparse point cloud, sequence frame
``gt.json``            dict (evaluation only)       :class:`GroundTruth`; never read in training
=====================  ===========================  ============================================

Conventions (docs/design.md section 3): column vectors, OpenCV cameras (+x right, +y down, +z
forward), ``x_cam = R_cam_seq @ x_seq + t_cam_seq``; ``K`` in pixels of the stored image with pixel
centres at integer + 0.5. The *sequence frame* is the normalised frame: ``x_seq = scale * R_seq_src
@ (x_src - center_src)`` where ``src`` is the frame the reconstruction came in, the robust box
(10th/90th quantiles) of the object cloud has diagonal 1 and ``R_seq_src`` is the PCA (or the
dataset's own) alignment. Readers that ablate PCA undo ``R_seq_src`` only.

Member names are lower case, so readers that lower-case names (webdataset's default) agree.
Only ``jpg``, ``png``, ``json`` and ``npy`` (``allow_pickle=False``) members are ever decoded;
any member whose extension could hold a pickle is refused (:class:`UnsafeShardError`).

:func:`decode_sample` checks every value it returns, so no reader sees a bad one: ``meta.json``
fields have their types and ranges (``num_views`` equal to the views stored, ``image_size`` equal
to the decoded images, a finite ``R_seq_src``, ``center_src`` and positive ``scale``), arrays have
their shapes and a real dtype, and nothing decoded holds a NaN or an infinity (cameras, cloud,
``meta.json``, ``gt.json``). A non-finite value raises :class:`NonFiniteValueError`, anything else
malformed a ``ValueError`` / ``KeyError``; readers skip and count such samples.
"""

from __future__ import annotations

import io
import json
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

SCHEMA_VERSION = 1

META = "meta.json"
RGB = "{view:02d}.rgb.jpg"
MASK = "{view:02d}.mask.png"
VALID = "{view:02d}.valid.png"
INTRINSICS = "k.npy"
ROTATION = "r_cam_seq.npy"
TRANSLATION = "t_cam_seq.npy"
POINTS = "points.npy"
GROUND_TRUTH = "gt.json"

SAFE_EXTENSIONS = frozenset({"jpg", "jpeg", "png", "json", "npy"})
UNSAFE_EXTENSIONS = frozenset(
    {"pyd", "pickle", "pkl", "pth", "pt", "ckpt", "torch", "npz", "joblib", "mp", "msgpack"}
)

# Keys of a collated training batch (B groups, K views each, crops of size H x W):
BATCH_IMAGE = "image"  # float32 (B, K, 3, H, W) in [0, 1]
BATCH_MASK = "mask"  # float32 (B, K, H, W) object mask (dataset's, imperfect)
BATCH_VALID = "valid"  # bool (B, K, H, W) real image content, not padding or occlusion
BATCH_K = "K"  # float32 (B, K, 3, 3) pixel intrinsics of the crop
BATCH_R = "R_cam_seq"  # float32 (B, K, 3, 3)
BATCH_T = "t_cam_seq"  # float32 (B, K, 3)
BATCH_POINTS = "points"  # float32 (B, P, 3) sparse cloud, sequence frame, resampled to P
BATCH_CATEGORY = "category"  # list[str]; reporting only, never used for conditioning
BATCH_SEQUENCE = "sequence_id"  # list[str]
# Evaluation batches only (never present in a training batch):
BATCH_R_GT = "R_cam_obj"  # float32 (B, K, 3, 3) true object-to-camera rotation
BATCH_SYMMETRY = "symmetry"  # int64 (B,) symmetry class (0 continuous, 1, 2, 4)

GROUND_TRUTH_BATCH_KEYS = frozenset({BATCH_R_GT, BATCH_SYMMETRY})


class UnsafeShardError(ValueError):
    """A shard member has a type that could execute code when decoded (e.g. a pickle)."""


class NonFiniteValueError(ValueError):
    """A decoded member holds a NaN or an infinity."""


def _finite_array(value: Any, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as float64 of ``shape``, all finite; raises naming ``name``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numbers of shape {shape}") from None
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise NonFiniteValueError(f"{name} holds non-finite values")
    return arr


def _integer(value: Any, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


@dataclass
class SequenceMeta:
    """Per-group metadata stored as ``meta.json``.

    Attributes:
        sequence_id: unique id of the source sequence.
        category: category name (reporting only).
        num_views: V, the number of stored views.
        image_size: (H, W) of every stored view.
        frame_index: (V,) temporal index of each view in its video, for stratified sampling.
        num_frames: frames in the source video.
        R_seq_src: (3, 3) rotation of the normalisation ``x_seq = scale * R_seq_src @ (x_src - c)``.
        center_src: (3,) centre ``c`` in the source frame.
        scale: scalar ``scale``.
        source: which converter wrote it ("synthetic", "uco3d", ...).
        split: split name ("train", "val", "heldout", ...).
    """

    sequence_id: str
    category: str
    num_views: int
    image_size: tuple[int, int]
    frame_index: list[int]
    num_frames: int
    R_seq_src: list[list[float]] = field(default_factory=lambda: np.eye(3).tolist())
    center_src: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    scale: float = 1.0
    source: str = "synthetic"
    split: str = "train"
    schema_version: int = SCHEMA_VERSION

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SequenceMeta:
        """Decoded ``meta.json`` -> checked :class:`SequenceMeta` (see :meth:`validate`)."""
        if not isinstance(d, dict):
            raise ValueError(f"{META} must hold an object, got {type(d).__name__}")
        known = {f for f in cls.__dataclass_fields__}
        kwargs = {k: v for k, v in d.items() if k in known}
        if not isinstance(kwargs.get("image_size"), (list, tuple)):
            raise ValueError(f"meta.image_size must be [H, W], got {kwargs.get('image_size')!r}")
        kwargs["image_size"] = tuple(kwargs["image_size"])
        meta = cls(**kwargs)
        meta.validate()
        return meta

    def validate(self) -> None:
        """Raise ValueError (:class:`NonFiniteValueError` for a NaN or inf) on a bad field."""
        V = _integer(self.num_views, "meta.num_views", 1)
        if len(self.image_size) != 2:
            raise ValueError(f"meta.image_size must be [H, W], got {list(self.image_size)}")
        for n in self.image_size:
            _integer(n, "meta.image_size", 1)
        if not isinstance(self.frame_index, (list, tuple)) or len(self.frame_index) != V:
            raise ValueError(f"meta.frame_index must be a list of {V} entries (num_views)")
        for i in self.frame_index:
            _integer(i, "meta.frame_index", 0)
        _integer(self.num_frames, "meta.num_frames", 0)
        _finite_array(self.R_seq_src, "meta.R_seq_src", (3, 3))
        _finite_array(self.center_src, "meta.center_src", (3,))
        scale = _finite_array(self.scale, "meta.scale", ())
        if not scale > 0:
            raise ValueError(f"meta.scale must be > 0, got {self.scale!r}")


@dataclass
class GroundTruth:
    """Evaluation-only truth stored as ``gt.json``; training code never decodes it.

    Attributes:
        R_cam_obj: (V, 3, 3) true object-to-camera rotation of each view
            (object frame: +y up, +z front; docs/design.md section 10).
        R_seq_obj: (3, 3) object-to-sequence rotation, ``x_seq = R_seq_obj @ x_obj`` (up to scale
            and translation).
        symmetry: symmetry class of the category (0 continuous, 1 none, 2, 4).
    """

    R_cam_obj: list[list[list[float]]]
    R_seq_obj: list[list[float]]
    symmetry: int

    def validate(self, num_views: int) -> None:
        """Raise ValueError (:class:`NonFiniteValueError` for a NaN or inf) on a bad field."""
        _finite_array(self.R_cam_obj, "gt.R_cam_obj", (num_views, 3, 3))
        _finite_array(self.R_seq_obj, "gt.R_seq_obj", (3, 3))
        if isinstance(self.symmetry, bool) or self.symmetry not in (0, 1, 2, 4):
            raise ValueError(f"gt.symmetry must be 0, 1, 2 or 4, got {self.symmetry!r}")


@dataclass
class SequenceGroup:
    """One decoded shard sample (numpy arrays, shapes as in the module docstring)."""

    key: str
    meta: SequenceMeta
    rgb: np.ndarray  # uint8 (V, H, W, 3)
    mask: np.ndarray  # uint8 (V, H, W) 0/255
    valid: np.ndarray  # uint8 (V, H, W) 0/255
    K: np.ndarray  # float32 (V, 3, 3)
    R_cam_seq: np.ndarray  # float32 (V, 3, 3)
    t_cam_seq: np.ndarray  # float32 (V, 3)
    points: np.ndarray  # float32 (P, 3)
    ground_truth: GroundTruth | None = None

    def validate(self) -> None:
        """Raise ValueError naming the first field whose shape or dtype is wrong."""
        V = self.meta.num_views
        H, W = self.meta.image_size
        expected = {
            "rgb": ((V, H, W, 3), np.uint8),
            "mask": ((V, H, W), np.uint8),
            "valid": ((V, H, W), np.uint8),
            "K": ((V, 3, 3), np.float32),
            "R_cam_seq": ((V, 3, 3), np.float32),
            "t_cam_seq": ((V, 3), np.float32),
        }
        for name, (shape, dtype) in expected.items():
            arr = getattr(self, name)
            if arr.shape != shape or arr.dtype != dtype:
                raise ValueError(
                    f"{name} must be {np.dtype(dtype).name} {shape}, got {arr.dtype} {arr.shape}"
                )
        if self.points.ndim != 2 or self.points.shape[1] != 3 or self.points.dtype != np.float32:
            raise ValueError(
                f"points must be float32 (P, 3), got {self.points.dtype} {self.points.shape}"
            )
        if "." in self.key:
            raise ValueError(f"key must not contain dots (webdataset splits on them): {self.key!r}")
        if len(self.meta.frame_index) != V:
            raise ValueError(
                f"meta.frame_index must have {V} entries, got {len(self.meta.frame_index)}"
            )

    def check_values(self) -> None:
        """Raise :class:`NonFiniteValueError` naming the first camera or cloud array holding a NaN
        or an infinity, ValueError for a non-positive focal length. Readers call it on every
        decoded sample (a non-finite camera would make a whole step's loss or metric NaN)."""
        for name in ("K", "R_cam_seq", "t_cam_seq", "points"):
            if not np.isfinite(getattr(self, name)).all():
                raise NonFiniteValueError(f"{name} holds non-finite values")
        if not (self.K[:, 0, 0] > 0).all() or not (self.K[:, 1, 1] > 0).all():
            raise ValueError("K must have positive focal lengths K[0, 0] and K[1, 1]")


def _encode_image(arr: np.ndarray, fmt: str, quality: int = 95) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    img = Image.fromarray(arr)
    if fmt == "jpg":
        img.save(buf, format="JPEG", quality=quality, subsampling=0)
    else:
        img.save(buf, format="PNG")
    return buf.getvalue()


def _encode_npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def encode_sample(group: SequenceGroup, jpeg_quality: int = 95) -> dict[str, Any]:
    """SequenceGroup -> webdataset sample dict of encoded bytes (``__key__`` included)."""
    group.validate()
    sample: dict[str, Any] = {"__key__": group.key}
    sample[META] = json.dumps(asdict(group.meta)).encode()
    for v in range(group.meta.num_views):
        sample[RGB.format(view=v)] = _encode_image(group.rgb[v], "jpg", jpeg_quality)
        sample[MASK.format(view=v)] = _encode_image(group.mask[v], "png")
        sample[VALID.format(view=v)] = _encode_image(group.valid[v], "png")
    sample[INTRINSICS] = _encode_npy(group.K)
    sample[ROTATION] = _encode_npy(group.R_cam_seq)
    sample[TRANSLATION] = _encode_npy(group.t_cam_seq)
    sample[POINTS] = _encode_npy(group.points)
    if group.ground_truth is not None:
        sample[GROUND_TRUTH] = json.dumps(asdict(group.ground_truth)).encode()
    return sample


def check_member_safe(name: str) -> None:
    """Raise :class:`UnsafeShardError` unless ``name``'s extension is a safe, known type."""
    ext = name.rsplit(".", 1)[-1].lower()
    if ext in UNSAFE_EXTENSIONS or ext not in SAFE_EXTENSIONS:
        raise UnsafeShardError(
            f"refusing shard member {name!r}: only {sorted(SAFE_EXTENSIONS)} are decoded "
            "(a pickle or unknown type could run code)"
        )


def decode_member(name: str, data: bytes) -> Any:
    """Decode one member by extension: images to uint8 arrays, json to objects, npy safely."""
    check_member_safe(name)
    ext = name.rsplit(".", 1)[-1].lower()
    if ext == "json":
        return json.loads(data)
    if ext == "npy":
        return np.load(io.BytesIO(data), allow_pickle=False)
    import cv2  # decodes JPEG/PNG several times faster than PIL

    buf = np.frombuffer(data, np.uint8)
    is_rgb = name.endswith((".rgb.jpg", ".rgb.jpeg", ".rgb.png"))
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR if is_rgb else cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError(f"shard member {name!r} is not a decodable image")
    return np.ascontiguousarray(img[..., ::-1]) if is_rgb else img


def _decode_array(sample: dict[str, Any], name: str) -> np.ndarray:
    arr = decode_member(name, sample[name])
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        raise ValueError(f"{name} must hold a real-valued array, got {getattr(arr, 'dtype', arr)}")
    return arr.astype(np.float32)


def decode_sample(sample: dict[str, Any], with_ground_truth: bool = False) -> SequenceGroup:
    """Webdataset sample of raw bytes -> validated :class:`SequenceGroup`.

    Every decoded value is checked (module docstring) before the group is returned; the image
    size and view count of ``meta.json`` are compared with the members before anything is
    allocated from them.

    Args:
        sample: mapping member name -> bytes, plus ``__key__`` (other ``__*__`` keys ignored).
        with_ground_truth: decode ``gt.json`` too. Training never sets this; the ground-truth
            member is not even parsed otherwise.

    Raises:
        UnsafeShardError: a member of an unsafe or unknown type is present.
        NonFiniteValueError: a decoded member holds a NaN or an infinity.
        ValueError / KeyError: a member is missing or malformed.
    """
    names = [k for k in sample if not k.startswith("__")]
    for name in names:
        check_member_safe(name)
    meta = SequenceMeta.from_dict(decode_member(META, sample[META]))
    V = meta.num_views
    H, W = meta.image_size
    stored = sum(1 for name in names if name.endswith(".rgb.jpg"))
    if stored != V:
        raise ValueError(f"meta.num_views is {V} but the sample stores {stored} views")

    def views(template: str) -> np.ndarray:
        arrays = []
        for v in range(V):
            arr = decode_member(template.format(view=v), sample[template.format(view=v)])
            if arr.shape[:2] != (H, W):
                raise ValueError(
                    f"{template.format(view=v)} is {arr.shape[1]}x{arr.shape[0]}, "
                    f"meta.image_size says {W}x{H}"
                )
            arrays.append(arr)
        return np.stack(arrays)

    valid_present = all(VALID.format(view=v) in sample for v in range(V))
    group = SequenceGroup(
        key=str(sample["__key__"]),
        meta=meta,
        rgb=views(RGB),
        mask=views(MASK),
        valid=views(VALID) if valid_present else np.full((V, H, W), 255, np.uint8),
        K=_decode_array(sample, INTRINSICS),
        R_cam_seq=_decode_array(sample, ROTATION),
        t_cam_seq=_decode_array(sample, TRANSLATION),
        points=_decode_array(sample, POINTS),
    )
    group.validate()
    group.check_values()
    if with_ground_truth:
        if GROUND_TRUTH not in sample:
            raise KeyError(f"sample {group.key!r} has no {GROUND_TRUTH} member")
        truth = decode_member(GROUND_TRUTH, sample[GROUND_TRUTH])
        if not isinstance(truth, dict):
            raise ValueError(f"{GROUND_TRUTH} must hold an object, got {type(truth).__name__}")
        group.ground_truth = GroundTruth(**truth)
        group.ground_truth.validate(V)
    return group
