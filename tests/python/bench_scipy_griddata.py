#!/usr/bin/env python3
"""Reference timing and accuracy of scipy's cubic griddata for ingest/src/surface/resample.rs.

Two ways to get the points:

  bench_scipy_griddata.py DIR
      Reads DIR/points.csv (header "x,y,z"), DIR/grid.txt ("origin_x origin_y spacing nx ny")
      and, if present, DIR/rust_cubic.csv (one value per grid node, row-major, x fastest).
      The Rust side writes all three:
        STEREOCT_BENCH_DIR=DIR cargo test --release -p stereoct-ingest \
            resample_timing_full_surface -- --ignored --nocapture

  bench_scipy_griddata.py --generate [--seed N]
      Builds the same kind of data itself: a 425 x 316 lattice at 0.240 mm, each point moved
      by up to a quarter pitch in x and y (numpy's generator, so not the Rust points).

Prints the griddata time, its max / RMS error against z = sin(x/7) cos(y/5), and, with
rust_cubic.csv, how far the Rust result is from scipy's and from the truth.
"""

import argparse
import os
import sys
import time

import numpy as np
from scipy.interpolate import griddata


def truth(x, y):
    return np.sin(x / 7.0) * np.cos(y / 5.0)


def generate(seed):
    pitch = 0.240
    nx, ny = 425, 316
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    x = i.ravel() * pitch + rng.uniform(-0.25, 0.25, nx * ny) * pitch
    y = j.ravel() * pitch + rng.uniform(-0.25, 0.25, nx * ny) * pitch
    return np.column_stack([x, y]), truth(x, y), (0.0, 0.0, pitch, nx, ny)


def load(directory):
    data = np.loadtxt(os.path.join(directory, "points.csv"), delimiter=",", skiprows=1)
    with open(os.path.join(directory, "grid.txt")) as f:
        ox, oy, spacing, nx, ny = f.read().split()
    grid = (float(ox), float(oy), float(spacing), int(nx), int(ny))
    rust_path = os.path.join(directory, "rust_cubic.csv")
    rust = np.loadtxt(rust_path) if os.path.exists(rust_path) else None
    return data[:, :2], data[:, 2], grid, rust


def errors(values, gx, gy):
    ok = np.isfinite(values)
    e = values[ok] - truth(gx[ok], gy[ok])
    return np.abs(e).max(), np.sqrt(np.mean(e * e)), int((~ok).sum())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("dir", nargs="?", help="directory with points.csv and grid.txt")
    ap.add_argument("--generate", action="store_true", help="build the jittered lattice here")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--repeat", type=int, default=3, help="timed runs; the best is reported")
    args = ap.parse_args()
    if args.generate == (args.dir is not None):
        ap.error("give either DIR or --generate")

    t0 = time.perf_counter()
    if args.generate:
        xy, z, grid, rust = *generate(args.seed), None
    else:
        xy, z, grid, rust = load(args.dir)
    t_load = time.perf_counter() - t0

    ox, oy, spacing, nx, ny = grid
    gx, gy = np.meshgrid(ox + spacing * np.arange(nx), oy + spacing * np.arange(ny))
    print(f"{len(z)} points -> {nx} x {ny} grid (loading took {t_load * 1e3:.0f} ms)")

    results = {}
    for method in ("cubic", "linear"):
        best = np.inf
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            out = griddata(xy, z, (gx, gy), method=method)
            best = min(best, time.perf_counter() - t0)
        results[method] = out
        emax, erms, nan = errors(out, gx, gy)
        print(f"scipy {method:<6} {best * 1e3:7.1f} ms   max err {emax:.3e}   rms {erms:.3e}"
              f"   ({nan} NaN)")

    if rust is not None:
        rust = rust.reshape(ny, nx)
        emax, erms, nan = errors(rust, gx, gy)
        print(f"rust  cubic                max err {emax:.3e}   rms {erms:.3e}   ({nan} NaN)")
        sc = results["cubic"]
        both = np.isfinite(rust) & np.isfinite(sc)
        # Rust also blanks triangles with overlong edges (hull slivers, holes): compare on
        # the nodes both fill, too.
        emax, erms, _ = errors(np.where(both, sc, np.nan), gx, gy)
        print(f"scipy cubic on the nodes rust fills: max err {emax:.3e}   rms {erms:.3e}")
        d = rust[both] - sc[both]
        print(f"rust - scipy cubic: max {np.abs(d).max():.3e}   rms {np.sqrt(np.mean(d * d)):.3e}"
              f"   NaN only in rust {int((np.isnan(rust) & ~np.isnan(sc)).sum())},"
              f" only in scipy {int((~np.isnan(rust) & np.isnan(sc)).sum())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
