"""Benchmark: batched RANSAC Wahba against the per-sequence Python loop of the same algorithm.

The problem mimics one training batch of the per-sequence alignment (docs/design.md section 7):
``groups`` sequences x ``views`` views x ``size`` x ``size`` feature pixels, about half of the
pixels visible (the rest zero weight, as padding), entropy-like weights in [0, 1], 3 degrees of
noise and 40% outliers (random directions, lower weights).

Timed, each as the median of ``repeats`` runs after one warm-up run:

- ``batched``: :func:`ransac_wahba`, all groups and hypotheses at once;
- ``loop``: :func:`ransac_wahba_loop`, the reference that loops over sequences and hypotheses in
  Python (the research-code structure), same maths and same random draws;
- ``group_loop``: :func:`ransac_wahba` called once per sequence (batched over hypotheses only),
  for context: it shows how much comes from batching the groups alone.

Usage: ``python benchmarks/bench_wahba.py [--threads T] [--repeats R]``.
"""

from __future__ import annotations

import inspect
import math
import statistics
import time
from collections.abc import Callable

import torch
from torch import Tensor

from lightning_canon.command_line import OneLineArgumentParser
from lightning_canon.geometry.rotations import geodesic_deg, random_rotation
from lightning_canon.geometry.wahba import (
    RansacWahbaResult,
    _check_pairs,
    _check_ransac_args,
    _sanitize,
    ransac_wahba,
    weighted_wahba,
)

# The reference: the algorithm of ``ransac_wahba``, one group and one hypothesis at a time, as a
# research-code-style Python loop. It draws the same uniforms as the batched sampler (one
# ``torch.rand`` of shape (G, I, S)), so for one seed both pick the same samples and, up to
# floating-point ties, return the same rotations (tests/geometry/test_wahba.py checks it).


def _ransac_one_group_loop(
    s: Tensor,
    d: Tensor,
    w: Tensor,
    valid: bool,
    u: Tensor,
    sample_size: int,
    cos_thr: float,
    refine_steps: int,
) -> tuple[Tensor, Tensor, bool, Tensor, Tensor, bool]:
    """Reference RANSAC for one group: s, d (N, 3) unit, w (N,), u (I, S) uniforms."""
    N = s.shape[0]
    eye = torch.eye(3, dtype=s.dtype, device=s.device)
    total = w.sum()

    def fit(ww: Tensor, idx: Tensor | None = None) -> tuple[Tensor, bool]:
        ss, dd = (s, d) if idx is None else (s[idx], d[idx])
        res = weighted_wahba(ss[None], dd[None], ww[None])
        return res.R[0], bool(res.ok[0]) and valid

    def cosines(R: Tensor) -> Tensor:
        return ((s @ R.T) * d).sum(-1)

    def refit(R: Tensor) -> tuple[Tensor, bool, Tensor]:
        inl = (cosines(R) > cos_thr) & (w > 0)
        R_new, ok_new = fit(torch.where(inl, w, torch.zeros_like(w)))
        return R_new, ok_new and int(inl.sum()) >= sample_size, inl

    R_global, global_ok = fit(w)
    cum = w.double().cumsum(0)
    best_score, R_best = -math.inf, None
    for i in range(u.shape[0]):
        holes: list[tuple[float, float]] = []
        idx = []
        for k in range(sample_size):
            x = float(u[i, k]) * (float(cum[-1]) - sum(h[1] for h in holes))
            for start, width in sorted(holes):
                if x >= start:
                    x += width
            x_t = torch.tensor([x], dtype=cum.dtype, device=cum.device)
            j = min(int(torch.searchsorted(cum, x_t, right=True)), N - 1)
            wj = float(w[j])
            holes.append((float(cum[j]) - wj, wj))
            idx.append(j)
        idx_t = torch.tensor(idx, device=s.device)
        R_i, ok_i = fit((w[idx_t] > 0).to(w.dtype), idx_t)
        if not ok_i:
            continue
        c = cosines(R_i)
        score = float((w * (c > cos_thr)).sum()) + 1e-3 * float((w * c).sum() / total)
        if score > best_score:
            best_score, R_best = score, R_i

    R, any_ok, fitted = R_global, global_ok, False
    fit_set = torch.zeros_like(w, dtype=torch.bool)
    if R_best is not None:
        R_fit, fit_ok, fit_set = refit(R_best)
        if fit_ok:
            R, any_ok, fitted = R_fit, True, True
    for _ in range(refine_steps):
        R_new, ok_new, new_set = refit(R)
        if ok_new:
            R, fit_set, fitted = R_new, new_set, True
    ok = valid and int((w > 0).sum()) >= sample_size and any_ok
    if not ok:
        R = R_global if global_ok else eye
    c = cosines(R)
    inl = (c > cos_thr) & (w > 0)
    denom = total.clamp_min(torch.finfo(w.dtype).tiny)
    converged = ok and fitted and bool((inl == fit_set).all())
    return R, (w * inl).sum() / denom, ok, inl, (w * c).sum() / denom, converged


def ransac_wahba_loop(src: Tensor, dst: Tensor, weights: Tensor, **options) -> RansacWahbaResult:
    """Reference loop version of :func:`ransac_wahba` (slow; host syncs; same maths).

    Arguments, their defaults and the result: those of :func:`ransac_wahba`.
    """
    bound = inspect.signature(ransac_wahba).bind(src, dst, weights, **options)
    bound.apply_defaults()
    names = ("iterations", "sample_size", "inlier_deg", "refine_steps", "generator")
    iterations, sample_size, inlier_deg, refine_steps, generator = map(bound.arguments.get, names)
    _check_pairs(src, dst, weights)
    _check_ransac_args(iterations, sample_size, inlier_deg, refine_steps)
    G = src.shape[0]
    cos_thr = math.cos(math.radians(inlier_deg))
    src, dst, w_all, valid_all = _sanitize(src, dst, weights)
    u_all = torch.rand(
        (G, iterations, sample_size), generator=generator, device=src.device, dtype=torch.float64
    )
    tiny = torch.finfo(src.dtype).tiny
    outs = []
    for g in range(G):
        ns, nd = src[g].norm(dim=-1), dst[g].norm(dim=-1)
        w = torch.where((ns > tiny) & (nd > tiny), w_all[g], torch.zeros_like(w_all[g]))
        s = src[g] / ns.clamp_min(tiny)[:, None]
        d = dst[g] / nd.clamp_min(tiny)[:, None]
        outs.append(
            _ransac_one_group_loop(
                s, d, w, bool(valid_all[g]), u_all[g], sample_size, cos_thr, refine_steps
            )
        )
    R, ratio, ok, inl, mean_cos, conv = zip(*outs, strict=True)
    dev = src.device
    return RansacWahbaResult(
        R=torch.stack(R),
        inlier_ratio=torch.stack(ratio),
        ok=torch.tensor(ok, device=dev),
        inliers=torch.stack(inl),
        mean_cosine=torch.stack(mean_cos),
        converged=torch.tensor(conv, device=dev),
    )


def make_alignment_problem(
    groups: int,
    views: int,
    size: int,
    outlier_ratio: float = 0.4,
    noise_deg: float = 3.0,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Synthetic alignment pairs in fp32.

    Returns:
        src (G, N, 3) unit directions in the sequence frame, dst (G, N, 3) matched unit
        directions in the cube frame (``dst ≈ R_cube_seq @ src`` for inliers), weights (G, N)
        (zero off the object), R_cube_seq (G, 3, 3); N = views * size * size.
    """
    g = torch.Generator().manual_seed(seed)
    N = views * size * size
    R = random_rotation(groups, generator=g, dtype=torch.float32)
    # each view sees a hemisphere of the cube around its own viewing direction
    view_dir = torch.randn(groups, views, 1, 3, generator=g)
    view_dir = view_dir / view_dir.norm(dim=-1, keepdim=True)
    src = torch.randn(groups, views, size * size, 3, generator=g)
    src = src / src.norm(dim=-1, keepdim=True)
    src = torch.where((src * view_dir).sum(-1, keepdim=True) < 0, -src, src)
    src = src.reshape(groups, N, 3)
    dst = src @ R.transpose(1, 2)
    dst = dst + torch.randn(groups, N, 3, generator=g) * math.radians(noise_deg) / math.sqrt(2)
    outlier = torch.rand(groups, N, generator=g) < outlier_ratio
    rnd = torch.randn(groups, N, 3, generator=g)
    dst = torch.where(outlier[..., None], rnd, dst)
    dst = dst / dst.norm(dim=-1, keepdim=True)
    # object mask: a disc covering ~half of each view's pixels
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    r2 = ((yy + 0.5 - size / 2) ** 2 + (xx + 0.5 - size / 2) ** 2) / (size / 2) ** 2
    visible = (r2 < 0.64).reshape(1, 1, -1).expand(groups, views, -1).reshape(groups, N)
    conf = torch.rand(groups, N, generator=g) ** 0.5  # (1 - H / log M)^2 stand-in
    conf = torch.where(outlier, 0.5 * conf, conf)
    weights = torch.where(visible, conf, torch.zeros_like(conf))
    return src, dst, weights, R


def _median_time(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def bench_ransac_wahba(
    groups: int = 8, views: int = 4, size: int = 64, repeats: int = 5, seed: int = 0
) -> dict[str, float]:
    """Time batched vs looped RANSAC Wahba on one synthetic batch.

    Returns:
        dict with ``batched_s``, ``loop_s``, ``group_loop_s`` (medians, seconds), ``speedup``
        (loop / batched), ``speedup_vs_group_loop``, ``max_err_deg`` and ``loop_max_diff_deg``
        (batched vs loop rotations, same seed), ``groups``, ``points``, ``threads``.
    """
    src, dst, w, R = make_alignment_problem(groups, views, size, seed=seed)

    def batched():
        return ransac_wahba(src, dst, w, generator=torch.Generator().manual_seed(seed))

    def loop():
        return ransac_wahba_loop(src, dst, w, generator=torch.Generator().manual_seed(seed))

    def group_loop():
        gen = torch.Generator().manual_seed(seed)
        return [
            ransac_wahba(src[i : i + 1], dst[i : i + 1], w[i : i + 1], generator=gen)
            for i in range(groups)
        ]

    t_batched = _median_time(batched, repeats)
    t_loop = _median_time(loop, repeats)
    t_group = _median_time(group_loop, repeats)
    a, b = batched(), loop()
    return {
        "batched_s": t_batched,
        "loop_s": t_loop,
        "group_loop_s": t_group,
        "speedup": t_loop / t_batched,
        "speedup_vs_group_loop": t_group / t_batched,
        "max_err_deg": float(geodesic_deg(a.R.double(), R.double()).max()),
        "loop_max_diff_deg": float(geodesic_deg(a.R.double(), b.R.double()).max()),
        "groups": float(groups),
        "points": float(src.shape[1]),
        "threads": float(torch.get_num_threads()),
    }


def main() -> None:
    parser = OneLineArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--groups", type=int, default=8)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    r = bench_ransac_wahba(args.groups, args.views, args.size, args.repeats)
    print(
        f"G={int(r['groups'])} N={int(r['points'])} threads={int(r['threads'])} "
        f"(100 hypotheses, 4-point samples, 25 deg, 3 refinement steps)"
    )
    print(f"batched ransac_wahba      median {r['batched_s'] * 1e3:9.1f} ms")
    print(f"loop over seqs and hyps   median {r['loop_s'] * 1e3:9.1f} ms")
    print(f"loop over seqs (batched)  median {r['group_loop_s'] * 1e3:9.1f} ms")
    print(f"speed-up vs loop          {r['speedup']:9.1f}x")
    print(f"speed-up vs seq loop      {r['speedup_vs_group_loop']:9.1f}x")
    print(
        f"max error {r['max_err_deg']:.3f} deg; batched vs loop max difference "
        f"{r['loop_max_diff_deg']:.2e} deg"
    )


if __name__ == "__main__":
    main()
