"""Compiled CPU kernels for the training step beside the network: softmax, labels, RANSAC.

The C source next to this file (``step.c``) is compiled on first use with the machine's C
compiler (``$CC``, else ``cc``) into a shared library cached under
``$LIGHTNING_CANON_KERNEL_CACHE`` (default ``~/.cache/lightning_canon/kernels``), one file per
source, compiler flags and CPU (``-march=native``: a cache shared by different machines keeps
one library per CPU model), and loaded with :mod:`ctypes`; the build takes well under a second.
Nothing here needs the Python or torch headers.

Every caller has a torch fallback that computes the same quantities: when no compiler is found,
the build fails, the tensors live on an accelerator, or ``LIGHTNING_CANON_KERNELS=0`` is set,
:func:`available` is False and the fallback runs (docs/performance.md). The fallback agrees with
the kernels to float32 rounding, not bit for bit.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import torch
from torch import Tensor

__all__ = [
    "MAX_SAMPLE_SIZE",
    "available",
    "direction_pairs",
    "load",
    "nearest_direction",
    "ransac_wahba_groups",
    "sample_by_weight",
    "softmax_ce_grad",
    "softmax_summary",
]

SOURCE = Path(__file__).with_name("step.c")
FLAGS = (
    "-O3",
    "-march=native",
    "-fno-math-errno",
    "-fno-trapping-math",
    "-ffp-contract=fast",
    "-shared",
    "-fPIC",
)
_DTYPES = (torch.float32, torch.bfloat16)
MAX_SAMPLE_SIZE = 64  # points per RANSAC hypothesis that sample_by_weight handles


def _cpu_identity() -> str:
    """The CPU model and its feature flags (what ``-march=native`` compiles for)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.machine() + platform.processor()
    keep = [line for line in lines if line.startswith(("model name", "flags", "Features"))]
    return "\n".join(dict.fromkeys(keep))  # one copy per distinct line


def _cache_dir() -> Path:
    root = os.environ.get("LIGHTNING_CANON_KERNEL_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "lightning_canon" / "kernels"


def _build(compiler: str) -> Path:
    """Compile ``SOURCE`` into the cache (atomically: concurrent builders cannot collide)."""
    source = SOURCE.read_bytes()
    key = hashlib.sha256(
        source + " ".join((compiler, *FLAGS)).encode() + _cpu_identity().encode()
    ).hexdigest()[:16]
    target = _cache_dir() / f"{SOURCE.stem}-{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        subprocess.run(
            [compiler, *FLAGS, str(SOURCE), "-o", tmp, "-lm"],
            check=True,
            capture_output=True,
            text=True,
            timeout=120,
        )
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


@functools.cache
def load() -> ctypes.CDLL | None:
    """The compiled kernels, or None (disabled, no compiler, or the build failed: warns once)."""
    if os.environ.get("LIGHTNING_CANON_KERNELS", "1").strip().lower() in ("0", "false", "off"):
        return None
    compiler = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if compiler is None:
        return None
    try:
        lib = ctypes.CDLL(str(_build(compiler)))
    except (OSError, subprocess.SubprocessError) as err:
        detail = getattr(err, "stderr", None) or err
        warnings.warn(
            f"lightning_canon: the CPU kernels did not build ({detail}); using torch operations",
            stacklevel=2,
        )
        return None
    ptr, i64, f32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_float
    for suffix in ("f32", "bf16"):
        summary = getattr(lib, f"softmax_summary_{suffix}")
        summary.argtypes = [ptr, i64, i64, i64, f32, ptr, ptr, ptr, ptr, ptr, ptr]
        summary.restype = None
        grad = getattr(lib, f"softmax_ce_grad_{suffix}")
        grad.argtypes = [ptr, i64, i64, i64, f32, ptr, ptr, ptr, ptr, ptr]
        grad.restype = None
    lib.nearest_direction.argtypes = [ptr, i64, ptr, i64, ptr]
    lib.nearest_direction.restype = None
    lib.ransac_wahba_groups.argtypes = [ptr] * 4 + [i64] * 4 + [f32, i64, ctypes.c_double]
    lib.ransac_wahba_groups.argtypes += [ptr] * 8
    lib.ransac_wahba_groups.restype = None
    lib.direction_pairs.argtypes = [ptr, ptr, ptr, i64, i64, ptr, ptr, ptr]
    lib.direction_pairs.restype = None
    lib.sample_by_weight.argtypes = [ptr, ptr, i64, i64, i64, i64, ptr, ptr]
    lib.sample_by_weight.restype = None
    return lib


def available(logits: Tensor) -> bool:
    """Whether the kernels run on ``logits``: loaded, on the CPU, float32 or bfloat16."""
    return logits.device.type == "cpu" and logits.dtype in _DTYPES and load() is not None


def _suffix(logits: Tensor) -> str:
    """The kernel variant for these logits (ValueError where none applies)."""
    cpu = logits.device.type == "cpu" and logits.dtype in _DTYPES
    if not cpu or logits.ndim < 2 or logits.shape[1] < 1:
        raise ValueError(
            "the kernels take (N, M, ...) float32 or bfloat16 CPU logits, got "
            f"{tuple(logits.shape)} {logits.dtype} on {logits.device}"
        )
    return "f32" if logits.dtype == torch.float32 else "bf16"


def _float32_cpu(name: str, tensor: Tensor, shape: tuple[int, ...]) -> Tensor:
    if tensor.shape != shape or tensor.dtype != torch.float32 or tensor.device.type != "cpu":
        raise ValueError(
            f"{name} must be a {shape} float32 CPU tensor, got {tuple(tensor.shape)} "
            f"{tensor.dtype} on {tensor.device}"
        )
    return tensor.detach().contiguous()


def _per_pixel(logits: Tensor, dtype: torch.dtype, **tensors: Tensor) -> list[Tensor]:
    """``tensors`` as contiguous CPU tensors of ``dtype``, each with one entry per pixel."""
    pixels = logits.shape[:1] + logits.shape[2:]
    out = []
    for name, tensor in tensors.items():
        if tensor.shape != pixels:
            raise ValueError(f"{name} must have shape {tuple(pixels)}, got {tuple(tensor.shape)}")
        out.append(tensor.detach().to("cpu", dtype).contiguous())
    return out


def softmax_summary(
    logits: Tensor, scale2: float, directions: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None]:
    """Per-pixel summary of ``softmax_m(logits * scale2 * ln 2)`` over dim 1.

    Args:
        logits: (N, M, ...) float32 or bfloat16 CPU logits (``available`` must hold).
        scale2: the base-2 scale, ``log2(e) / tau``.
        directions: optional (M, 3) unit vertex directions.

    Returns:
        ``(max_logit, argmax, log_norm2, entropy, direction)``, each (N, ...): the largest
        logit and the first vertex reaching it (int64), ``log2 sum_m 2^((logit - max) scale2)``,
        the entropy divided by ``log M``, and ``sum_m p_m directions[m]`` (N, ..., 3; not
        normalised; None without ``directions``).
    """
    suffix, lib = _suffix(logits), load()
    N, M = logits.shape[:2]
    pixel_shape = logits.shape[2:]
    x = logits.detach().contiguous()
    P = math.prod(pixel_shape)
    out = [torch.empty((N, *pixel_shape)) for _ in range(3)]
    argmax = torch.empty((N, *pixel_shape), dtype=torch.int64)
    if directions is not None and directions.shape != (M, 3):
        raise ValueError(f"directions must be ({M}, 3), got {tuple(directions.shape)}")
    dirs = None if directions is None else directions.detach().float().contiguous()
    direction = None if dirs is None else torch.empty((N, *pixel_shape, 3))
    getattr(lib, f"softmax_summary_{suffix}")(
        x.data_ptr(),
        N,
        M,
        P,
        float(scale2),
        None if dirs is None else dirs.data_ptr(),
        out[0].data_ptr(),
        argmax.data_ptr(),
        out[1].data_ptr(),
        out[2].data_ptr(),
        None if direction is None else direction.data_ptr(),
    )
    max_logit, log_norm2, entropy = out
    return max_logit, argmax, log_norm2, entropy, direction


def softmax_ce_grad(
    logits: Tensor,
    scale2: float,
    max_logit: Tensor,
    log_norm2: Tensor,
    target: Tensor,
    coef: Tensor,
) -> Tensor:
    """``coef * (softmax - onehot(target))`` per pixel, in the logits' dtype and layout.

    Args:
        logits: (N, M, ...) float32 or bfloat16 CPU logits.
        scale2: as in :func:`softmax_summary`.
        max_logit, log_norm2: (N, ...) from :func:`softmax_summary` of the same logits.
        target: (N, ...) int64 vertex per pixel, in [0, M).
        coef: (N, ...) float32 per-pixel factor (0: the pixel's gradient is exactly zero).

    Returns:
        (N, M, ...) gradient.
    """
    suffix, lib = _suffix(logits), load()
    N, M = logits.shape[:2]
    x = logits.detach().contiguous()
    grad = torch.empty_like(x)
    top, norm, cf = _per_pixel(
        x, torch.float32, max_logit=max_logit, log_norm2=log_norm2, coef=coef
    )
    (tgt,) = _per_pixel(x, torch.int64, target=target)
    getattr(lib, f"softmax_ce_grad_{suffix}")(
        x.data_ptr(),
        N,
        M,
        math.prod(x.shape[2:]),
        float(scale2),
        top.data_ptr(),
        norm.data_ptr(),
        tgt.data_ptr(),
        cf.data_ptr(),
        grad.data_ptr(),
    )
    return grad


def nearest_direction(points: Tensor, directions: Tensor) -> Tensor:
    """Index of the direction with the largest dot product with each point (0 for a zero point).

    Args:
        points: (..., 3) float32 CPU points.
        directions: (M, 3) unit directions.

    Returns:
        (...) int64 indices, the first of equal maxima.
    """
    if points.shape[-1:] != (3,) or directions.ndim != 2 or directions.shape[-1] != 3:
        raise ValueError(
            f"points must be (..., 3) and directions (M, 3), got {tuple(points.shape)} and "
            f"{tuple(directions.shape)}"
        )
    lib = load()
    flat = points.detach().float().reshape(-1, 3).contiguous()
    dirs = directions.detach().float().contiguous()
    label = torch.empty(flat.shape[0], dtype=torch.int64)
    lib.nearest_direction(
        flat.data_ptr(), flat.shape[0], dirs.data_ptr(), dirs.shape[0], label.data_ptr()
    )
    return label.reshape(points.shape[:-1])


def ransac_wahba_groups(
    pairs: Tensor,
    weights: Tensor,
    valid: Tensor,
    index: Tensor,
    cos_thr: float,
    refine_steps: int,
    rank_rtol: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Steps 1-4 of :func:`lightning_canon.geometry.wahba.ransac_wahba`, one group at a time.

    Args:
        pairs: (G, 9, N) float32 direction pairs, ``weights`` (G, N) float32 and ``valid`` (G,)
            bool, as ``_prepare_directions`` returns them.
        index: (G, I, S) int64 point indices of the hypotheses, in [0, N).
        cos_thr: inlier threshold on the cosine.
        refine_steps: local refinement refits.
        rank_rtol: uniqueness tolerance of every rotation solve.

    Returns:
        ``(R (G, 3, 3), ok, inliers (G, N), inlier_ratio, mean_cosine, converged)``, the
        fields of ``RansacWahbaResult``.
    """
    G, N = (pairs.shape[0], pairs.shape[-1]) if pairs.ndim == 3 else (-1, -1)
    x = _float32_cpu("pairs", pairs, (G, 9, N))
    w = _float32_cpu("weights", weights, (G, N))
    if valid.shape != (G,) or index.ndim != 3 or len(index) != G:
        raise ValueError("valid (G,) and index (G, I, S) must match pairs")
    I, S = index.shape[1:]
    idx = index.detach().to(torch.int64).contiguous()
    if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= N):
        raise ValueError(f"index must lie in [0, {N})")
    lib = load()
    ok_in = valid.detach().to(torch.uint8).contiguous()
    R = torch.empty(G, 3, 3)
    ok, converged = torch.empty(G, dtype=torch.uint8), torch.empty(G, dtype=torch.uint8)
    inliers = torch.empty(G, N, dtype=torch.uint8)
    ratio, mean_cos = torch.empty(G), torch.empty(G)
    work_cos, work_set = torch.empty(N), torch.empty(N, dtype=torch.uint8)
    lib.ransac_wahba_groups(
        *(t.data_ptr() for t in (x, w, ok_in, idx)),
        G,
        N,
        I,
        S,
        float(cos_thr),
        int(refine_steps),
        float(rank_rtol),
        *(t.data_ptr() for t in (R, ok, inliers, ratio, mean_cos, converged, work_cos, work_set)),
    )
    return R, ok.bool(), inliers.bool(), ratio, mean_cos, converged.bool()


def direction_pairs(src: Tensor, dst: Tensor, weights: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``_prepare_directions`` of :mod:`lightning_canon.geometry.wahba` in one pass.

    Args:
        src, dst: (G, N, 3) float32 CPU directions; weights: (G, N).

    Returns:
        ``(pairs (G, 9, N), weights (G, N), valid (G,) bool)``.
    """
    G, N = weights.shape if weights.ndim == 2 else (-1, -1)
    s = _float32_cpu("src", src, (G, N, 3))
    d = _float32_cpu("dst", dst, (G, N, 3))
    w = _float32_cpu("weights", weights, (G, N))
    pairs, kept = torch.empty(G, 9, N), torch.empty(G, N)
    valid = torch.empty(G, dtype=torch.uint8)
    load().direction_pairs(
        s.data_ptr(), d.data_ptr(), w.data_ptr(), G, N, pairs.data_ptr(), kept.data_ptr(),
        valid.data_ptr(),
    )  # fmt: skip
    return pairs, kept, valid.bool()


def sample_by_weight(weights: Tensor, uniform: Tensor) -> Tensor:
    """``_sample_by_weight`` of :mod:`lightning_canon.geometry.wahba` given its uniform draws.

    Args:
        weights: (G, N) float32 non-negative CPU weights.
        uniform: (G, I, S) float64 draws in [0, 1), S <= :data:`MAX_SAMPLE_SIZE`.

    Returns:
        (G, I, S) int64 indices.
    """
    G, N = weights.shape if weights.ndim == 2 else (-1, -1)
    w = _float32_cpu("weights", weights, (G, N))
    if uniform.ndim != 3 or len(uniform) != G or uniform.dtype != torch.float64:
        raise ValueError(f"uniform must be (G, I, S) float64, got {tuple(uniform.shape)}")
    I, S = uniform.shape[1:]
    if not 0 < S <= MAX_SAMPLE_SIZE or N < 1:
        raise ValueError(f"sample size {S} outside [1, {MAX_SAMPLE_SIZE}] or no points")
    u = uniform.detach().cpu().contiguous()
    index = torch.empty(G, I, S, dtype=torch.int64)
    work = torch.empty(N, dtype=torch.float64)
    load().sample_by_weight(
        w.data_ptr(), u.data_ptr(), G, N, I, S, index.data_ptr(), work.data_ptr()
    )
    return index
