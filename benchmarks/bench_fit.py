"""Benchmark of the material fit stage (pipeline.brdf.materials.fit_materials).

Synthetic object with 5 materials, >= 2,000,000 lumitexels x ~8 samples by default; prints
seconds per step, total and peak memory. On a subset it then times a naive implementation of
the same per-cluster fit and projection steps (scipy ``least_squares`` per cluster fit with a
numpy residual/Jacobian, ``scipy.optimize.nnls`` in a Python loop per lumitexel) against the
product kernels on the same lumitexels, and prints the speed ratio with the errors reached.
No assertions: it only prints figures.

    python benchmarks/bench_fit.py                      # 2M lumitexels
    python benchmarks/bench_fit.py --lumitexels 200000  # smaller
    python benchmarks/bench_fit.py --surface            # the surface projection (positions on a
                                                        # 1 m plane, samples spread over 24 shots)
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.brdf import fitting as ft  # noqa: E402
from pipeline.brdf import lafortune as lf  # noqa: E402
from pipeline.brdf import materials as mt  # noqa: E402
from pipeline.brdf import projection as pj  # noqa: E402
from pipeline.brdf import synthetic as sy  # noqa: E402


def peak_rss_gb() -> float:
    """Peak resident set size of this process in GB (Linux: ru_maxrss in kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2


def naive_fit(offsets, u, v, r, sel, init):
    """scipy least_squares on the plain radiance residual with numpy evaluation."""
    from scipy.optimize import least_squares

    rows = ft.sample_rows(offsets, sel)
    uu, vv, rr = u[rows].astype(np.float64), v[rows].astype(np.float64), r[rows].astype(np.float64)
    k = lf.lobe_count(init)
    shape = init.shape
    dxy = uu[:, 0] * vv[:, 0] + uu[:, 1] * vv[:, 1]
    dz = uu[:, 2] * vv[:, 2]
    uz = uu[:, 2]

    def parts(x):
        p = x.reshape(shape)
        val = np.repeat(p[None, :, 0], len(uz), 0)
        jac = np.zeros((len(uz), 3, shape[1]))
        jac[:, :, 0] = uz[:, None]
        for i in range(k):
            b = p[None, :, 1 + 3 * i] * dxy[:, None] + p[None, :, 2 + 3 * i] * dz[:, None]
            n = p[None, :, 3 + 3 * i]
            pos = b > 0
            bb = np.where(pos, b, 1.0)
            t = np.where(pos, bb ** n, 0.0)
            val += t
            jac[:, :, 1 + 3 * i] = np.where(pos, n * t / bb * dxy[:, None] * uz[:, None], 0)
            jac[:, :, 2 + 3 * i] = np.where(pos, n * t / bb * dz[:, None] * uz[:, None], 0)
            jac[:, :, 3 + 3 * i] = np.where(pos, t * np.log(bb) * uz[:, None], 0)
        return val * uz[:, None] - rr, jac

    def fun(x):
        return parts(x)[0].ravel()

    def jac(x):
        j = parts(x)[1]  # (n, 3, P) -> (3n, 3P) block structure
        full = np.zeros((len(uz), 3, 3, shape[1]))
        for c in range(3):
            full[:, c, c] = j[:, c]
        return full.reshape(3 * len(uz), -1)

    lb, ub = lf.lower_bounds(k).ravel(), lf.upper_bounds(k).ravel()
    x0 = np.clip(np.asarray(init, np.float64).ravel(), lb, ub)
    with np.errstate(over="ignore", invalid="ignore"):  # no energy bound here: probes overflow
        res = least_squares(fun, x0, jac=jac, bounds=(lb, ub), method="trf")
    return res.x.reshape(shape)


def naive_project(basis, nbasis, cluster, offsets, u, v, r, sel):
    """scipy.optimize.nnls per lumitexel in a Python loop (plain least squares)."""
    from scipy.optimize import nnls

    out = np.zeros((len(sel), basis.shape[1]))
    for li, lum in enumerate(sel):
        a, b = offsets[lum], offsets[lum + 1]
        if b == a:
            out[li, 0] = 1.0
            continue
        k = cluster[li]
        cols = [lf.radiance(basis[k, j], u[a:b], v[a:b]).ravel() for j in range(nbasis[k])]
        out[li, :nbasis[k]] = nnls(np.stack(cols, 1), r[a:b].ravel().astype(np.float64))[0]
    return out


def compare_naive(data, fit, n_sub, seed=0):
    """Time product vs naive per-cluster fits + projection on n_sub lumitexels."""
    rng = np.random.default_rng(seed)
    n_lum = len(data.offsets) - 1
    sub = np.sort(rng.choice(n_lum, min(n_sub, n_lum), replace=False)).astype(np.int64)
    cl_sub = fit.cluster[sub]
    n_s = int((data.offsets[sub + 1] - data.offsets[sub]).sum())
    init = fit.cluster_params.astype(np.float64) * np.array([1.1, 1.0, 1.0, 0.8] + [1.0, 1.0, 0.8] * (fit.lobe_count - 1))
    res = {}
    for name in ("product", "naive"):
        t = time.perf_counter()
        params = []
        for k in range(len(init)):
            members = sub[cl_sub == k]
            if len(members) == 0:
                params.append(init[k])
            elif name == "product":
                params.append(ft.fit_brdf(data.offsets, data.u, data.v, data.r, members,
                                          fit.lobe_count, init=init[k], intensity_weight=1.0).params)
            else:
                params.append(naive_fit(data.offsets, data.u, data.v, data.r, members, init[k]))
        params = np.stack(params)
        t_fit = time.perf_counter() - t
        basis, nbasis = pj.build_bases(params, fit.cluster, data.texel, fit.basis_params.shape[1])
        t = time.perf_counter()
        if name == "product":
            w = pj.project(basis, nbasis, cl_sub, data.offsets, data.u, data.v, data.r, sub, 1.0)
        else:
            w = naive_project(basis, nbasis, cl_sub, data.offsets, data.u, data.v, data.r, sub)
        t_proj = time.perf_counter() - t
        sse_c = ft.assigned_sse(params[:, None], np.ones((len(sub), 1)), cl_sub, data.offsets,
                                data.u, data.v, data.r, sub).sum()
        sse_p = ft.assigned_sse(basis, w, cl_sub, data.offsets, data.u, data.v, data.r, sub).sum()
        res[name] = dict(fit_s=t_fit, project_s=t_proj, rms_clusters=ft.rms_of(sse_c, n_s),
                         rms_projected=ft.rms_of(sse_p, n_s))
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lumitexels", type=int, default=2_000_000)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--materials", type=int, default=5)
    ap.add_argument("--naive-subset", type=int, default=20000, help="lumitexels for the naive comparison")
    ap.add_argument("--auto", action="store_true", help="automatic |M| instead of the true count")
    ap.add_argument("--surface", action="store_true",
                    help="surface projection with its validation (lumitexels on a 1 m plane, 24 shots)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)

    side = int(np.ceil(np.sqrt(args.lumitexels)))
    t = time.perf_counter()
    data = sy.make_lumitexels(args.materials, width=side, height=int(np.ceil(args.lumitexels / side)),
                              samples=(args.samples - 2, args.samples + 2), seed=0,
                              patches_per_material=4)
    print(f"data: {len(data.offsets) - 1} lumitexels, {data.offsets[-1]} samples, "
          f"{time.perf_counter() - t:.1f} s to generate, rss {peak_rss_gb():.2f} GB")
    # warm the numba caches on a tiny problem so the timings below are the stage's, not the JIT's
    t = time.perf_counter()
    tiny = sy.make_lumitexels(2, width=24, height=24, seed=1)
    mt.fit_materials(tiny.offsets, tiny.u, tiny.v, tiny.r, tiny.texel,
                     mt.MaterialFitConfig(materials=2, subset_size=300, pfa_iterations=3))
    print(f"jit warm-up: {time.perf_counter() - t:.1f} s")

    rss_before = peak_rss_gb()
    extra = {}
    if args.surface:  # the texel grid as positions on a 1 m plane; shots at random per sample
        extra["position"] = np.c_[data.texel / float(side), np.zeros(len(data.texel))]
        extra["sample_shot"] = np.random.default_rng(2).integers(0, 24, int(data.offsets[-1]))
    cfg = mt.MaterialFitConfig(materials=None if args.auto else args.materials,
                               projection="surface" if args.surface else "auto")
    fit = mt.fit_materials(data.offsets, data.u, data.v, data.r, data.texel, cfg, **extra)
    print(f"projection: {fit.projection}")
    print("\nfit_materials seconds per step:")
    for k, val in fit.timings.items():
        print(f"  {k:8s} {val:8.2f}")
    print(f"peak rss {peak_rss_gb():.2f} GB (before the fit {rss_before:.2f} GB, data included)")
    print(f"clusters {len(fit.cluster_params)}, lobes {fit.lobe_count}")
    print(f"1-RMS {fit.rms_single:.5f}  C-RMS {fit.rms_clusters:.5f}  "
          f"P-RMS {fit.rms_projected:.5f}  F-RMS {fit.rms_pfa:.5f}")
    purity = []
    for m in range(args.materials):
        dom = [k for k in range(len(fit.cluster_params))
               if np.bincount(data.material[fit.cluster == k], minlength=args.materials).argmax() == m]
        purity.append(float(np.isin(fit.cluster[data.material == m], dom).mean()))
    print("per material fraction in clusters it dominates:", np.round(purity, 4))

    print(f"\nnaive comparison on {args.naive_subset} lumitexels (same steps, same start):")
    cmp = compare_naive(data, fit, args.naive_subset)
    for name, d in cmp.items():
        print(f"  {name:8s} fit {d['fit_s']:7.2f} s  project {d['project_s']:7.2f} s  "
              f"C-RMS {d['rms_clusters']:.5f}  P-RMS {d['rms_projected']:.5f}")
    speed_fit = cmp["naive"]["fit_s"] / max(cmp["product"]["fit_s"], 1e-9)
    speed_proj = cmp["naive"]["project_s"] / max(cmp["product"]["project_s"], 1e-9)
    speed = ((cmp["naive"]["fit_s"] + cmp["naive"]["project_s"])
             / max(cmp["product"]["fit_s"] + cmp["product"]["project_s"], 1e-9))
    print(f"  speed ratio: fit {speed_fit:.1f}x, projection {speed_proj:.1f}x, together {speed:.1f}x")
    if args.json:
        out = dict(fit=fit.to_dict(), peak_rss_gb=peak_rss_gb(), purity=purity, naive=cmp,
                   speed_ratio=speed)
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
