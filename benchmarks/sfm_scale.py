"""sfm against COLMAP as scenes grow: registered views, ATE and wall time at several view counts, side by side in
one bench per view count (harness.app.bench.bench), and the growth exponent of each method's time.

Usage: .venv/bin/python benchmarks/sfm_scale.py [--views 20,50,100] [--datasets synthetic-forward,synthetic-orbit]
           [--methods sfm,colmap] [--set dataset.width=1008 --set dataset.height=756 ...] [--seed 0]
           [--out recordings/sfm-scale]
Each view count is one bench (`--set dataset.n_views=N` plus the --set values; options that are not loader
options apply to every method, so keep method options out of --set or name only shared ones such as pairs=...).
Prints one row per (dataset, views, method): registered, ate_rel, time (method wall time, loading excluded),
the time ratio to the first method, and per (dataset, method) the exponent b of time ~ a * views^b fitted by
least squares on log time vs log views (ok runs only). Times are comparable only within one bench: the methods
of a row ran one after the other in the same process, on the same machine, under the same load.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path


def growth_exponent(views: list[int], times: list[float]) -> float:
    """b of time = a * views^b by least squares in log-log (nan with fewer than two points)."""
    pts = [(math.log(v), math.log(t)) for v, t in zip(views, times) if t and t > 0]
    if len(pts) < 2:
        return float("nan")
    mx = sum(x for x, _ in pts) / len(pts)
    my = sum(y for _, y in pts) / len(pts)
    sxx = sum((x - mx) ** 2 for x, _ in pts)
    return sum((x - mx) * (y - my) for x, y in pts) / sxx if sxx > 0 else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", default="50,100,200")
    ap.add_argument("--datasets", default="synthetic-forward,synthetic-orbit")
    ap.add_argument("--methods", default="sfm,colmap")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="recordings/sfm-scale")
    ap.add_argument("--data-root", default=None)
    args = ap.parse_args()

    from harness.app.bench import bench

    methods = args.methods.split(",")
    datasets = args.datasets.split(",")
    views = [int(v) for v in args.views.split(",")]
    overrides = dict(s.split("=", 1) for s in args.sets)
    rows = []  # (dataset, views, method, result)
    for n in views:
        results, _, folder = bench(methods, datasets, [args.seed], overrides={**overrides, "dataset.n_views": str(n)},
                                   out_dir=Path(args.out), data_root=args.data_root,
                                   progress=lambda r: print(f"  {r['dataset']} {r['method']}: {r['status']} "
                                                            f"{r['n_registered']}/{r['n_images']}", flush=True))
        print(f"views {n}: bench {folder}", flush=True)
        rows += [(r["dataset"], n, r["method"], r) for r in results]

    def time_of(r):
        return (r.get("time_s") or {}).get("method") if r["status"] == "ok" else None

    print("\n| dataset | views | method | registered | ate_rel % | time s | time / " + methods[0] + " |")
    print("|---|---|---|---|---|---|---|")
    for dataset in datasets:
        for n in views:
            base = next((time_of(r) for d, v, m, r in rows if d == dataset and v == n and m == methods[0]), None)
            for d, v, m, r in rows:
                if d != dataset or v != n:
                    continue
                ate = (r.get("metrics") or {}).get("ate_rel")
                t = time_of(r)
                ratio = f"{t / base:.2f}" if t and base else "-"
                print(f"| {d} | {v} | {m} | {r['n_registered']}/{r['n_images']} | "
                      f"{'-' if ate is None else f'{100 * ate:.3g}'} | {'-' if t is None else f'{t:.1f}'} | {ratio} |"
                      + ("" if r["status"] == "ok" else f" {r['status']}: {r.get('error')}"))
    print("\n| dataset | method | growth exponent (time ~ views^b) |")
    print("|---|---|---|")
    for dataset in datasets:
        for method in methods:
            pts = [(v, time_of(r)) for d, v, m, r in rows if d == dataset and m == method and time_of(r)]
            b = growth_exponent([v for v, _ in pts], [t for _, t in pts])
            print(f"| {dataset} | {method} | {b:.2f} |")


if __name__ == "__main__":
    main()
