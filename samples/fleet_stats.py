#!/usr/bin/env python3
"""Per-layer and per-build statistics across many stereoct stores, and how each build
compares with the fleet: "is machine 3 drifting compared with the others, build by build?"

    .venv/bin/python samples/fleet_stats.py STORE_OR_URL... [--json | --csv] [--by-layer]
        [--threshold 3.5]

Each STORE_OR_URL is a store `stereoct ingest` wrote: a local path or an s3:// URL (read
through fsspec/s3fs; credentials and endpoint from AWS_ACCESS_KEY_ID,
AWS_SECRET_ACCESS_KEY, AWS_REGION and AWS_ENDPOINT_URL).

Per layer, the numbers `stereoct stats --json` gives, computed the same way from the
store's arrays (never from stereoct): count, mean, standard deviation and 1st / 99th
percentile of the powder layer thickness T, the densification D and the fused layer
thickness F in parts (geometry != 0) and in powder, of the build height H in parts, its
drift from `N x nominal layer`, and the share of nodes whose |T - nominal| exceeds the
metric uncertainty. NaN is no data and is left out. Values in um (the store holds mm).

Per build, for each of a few per-layer figures (the part/powder means, the height drift,
the share outside the tolerance): the mean and standard deviation over the build's layers
and the least-squares trend, per layer and per mm of nominal build height. Per fleet, for
each build, how far its mean and its trend lie from the fleet median in robust sigmas
(1.4826 x the median absolute deviation); beyond --threshold it is flagged.

Dask does the reading and the per-layer reductions: one graph over all the stores, layer
slabs as blocks, computed once. Percentiles are exact per layer, as stats gives them, so a
block holds a whole layer (stores chunked in tiles are rechunked into layer slabs). Each
layer's values are checked against the crc32c its record holds, so a chunk missing or
rewritten is an error, not a layer of no data.
"""

import argparse
import csv
import io
import json
import math
import os
import sys

import dask
import dask.array as da
import google_crc32c
import numpy as np
import zarr

FORMAT_VERSIONS = range(1, 7)
CHANNELS = ("thickness", "densification", "fused_thickness", "height", "geometry")
SPLIT_METRICS = ("thickness", "densification", "fused_thickness")
SUMMARY_STATS = ("count", "mean", "std", "p1", "p99")
# Table 3.1's +-12 um, what stats falls back to when the store gives no uncertainty.
DEFAULT_TOLERANCE_UM = 12.0
# Iglewicz and Hoaglin's cut for the modified z-score.
DEFAULT_THRESHOLD = 3.5
MAD_TO_SIGMA = 1.4826

# The per-layer figures the build summary and the fleet comparison follow.
BUILD_METRICS = {
    "thickness_part_um": ("T parts", lambda l: l["thickness"]["part"]["mean"]),
    "thickness_powder_um": ("T powder", lambda l: l["thickness"]["powder"]["mean"]),
    "densification_part_um": ("D parts", lambda l: l["densification"]["part"]["mean"]),
    "fused_thickness_part_um": ("F parts", lambda l: l["fused_thickness"]["part"]["mean"]),
    "height_drift_um": ("H drift", lambda l: l["height_drift_um"]),
    "thickness_outside_fraction": ("T out", lambda l: l["thickness_outside"]),
}


class StoreError(Exception):
    """A path or URL that is not a readable stereoct store."""


# ------------------------------------------------------------------------------------------
# Opening stores


def storage_options(url):
    """fsspec options for an s3:// URL from the standard AWS variables (s3fs reads the keys
    itself; the endpoint and region it does not take from the environment everywhere)."""
    if not url.startswith("s3://"):
        return None
    opts = {}
    if os.environ.get("AWS_ENDPOINT_URL"):
        opts["endpoint_url"] = os.environ["AWS_ENDPOINT_URL"]
    if os.environ.get("AWS_REGION"):
        opts["client_kwargs"] = {"region_name": os.environ["AWS_REGION"]}
    return opts


def channel_array(root, name):
    """Level 0 of a channel's OME-Zarr multiscales (the full-resolution array)."""
    group = root[name]
    attrs = group.attrs.asdict()
    multiscales = attrs.get("ome", attrs).get("multiscales") or [{}]
    path = (multiscales[0].get("datasets") or [{"path": "0"}])[0]["path"]
    return group[path]


def open_store(url):
    """The store's header (root attributes) and its arrays; StoreError naming `url` when
    it is not a stereoct store."""
    def fail(reason):
        return StoreError(f"{url}: not a stereoct store ({reason})")

    if "://" not in url and not os.path.isdir(url):
        raise fail("no such directory")
    try:
        root = zarr.open_group(url, mode="r", zarr_format=3,
                               storage_options=storage_options(url))
    except FileNotFoundError:
        raise fail("no zarr.json") from None
    except Exception as e:  # zarr and fsspec raise many kinds for a missing or bad group
        raise fail(f"{type(e).__name__}: {e}") from None
    header = root.attrs.asdict().get("stereoct")
    if not isinstance(header, dict):
        raise fail('no "stereoct" attributes')
    if header.get("format_version") not in FORMAT_VERSIONS:
        raise StoreError(
            f"{url}: store format version {header.get('format_version')!r} is not supported")
    grid = header.get("grid") if isinstance(header.get("grid"), dict) else {}
    for key, value in (("grid nx", grid.get("nx")), ("grid ny", grid.get("ny")),
                       ("layer_spacing_mm", header.get("layer_spacing_mm"))):
        if not isinstance(value, (int, float)) or not value > 0:
            raise fail(f"{key} is {value!r}")
    arrays = {}
    for name in CHANNELS:
        try:
            arr = channel_array(root, name)
        except Exception as e:
            raise fail(f"channel {name}: {type(e).__name__}: {e}") from None
        if arr.ndim != 3 or arr.shape[1:] != (grid.get("ny"), grid.get("nx")):
            raise fail(f"channel {name} has shape {arr.shape}, grid is "
                       f"ny = {grid.get('ny')}, nx = {grid.get('nx')}")
        arrays[name] = arr
    layers = sorted(set(header.get("layers", [])))
    first = header.get("first_layer", 1)
    for layer in layers:
        if not 0 <= layer - first < arrays["thickness"].shape[0]:
            raise fail(f"layer {layer} is listed but lies beyond the arrays' z extent")
    if header.get("rewrite"):
        print(f"warning: {url}: an interrupted or running rewrite; metrics of listed "
              "layers may be stale", file=sys.stderr)
    checksums = layer_checksums(root, header, layers, fail)
    return {"url": url, "header": header, "layers": layers, "arrays": arrays,
            "checksums": checksums}


def layer_checksums(root, header, layers, fail):
    """Per listed layer, the crc32c of each channel's values its record holds (None for
    records without them, before format 3). Format 1 kept the records in the root."""
    records = header.get("layer_records")
    if isinstance(records, dict):
        records = {str(k): v for k, v in records.items()}
    else:
        try:
            # One concurrent read of every record's metadata.
            members = root["records"].members(max_depth=0)
        except KeyError:
            members = ()
        records = {name: g.attrs.asdict().get("stereoct", {}) for name, g in members}
    missing = [layer for layer in layers if str(layer) not in records]
    if missing:
        raise fail(f"layer {missing[0]} is listed without a record")
    return [records[str(layer)].get("checksums") for layer in layers]


def nominal_layer_um(header):
    """The manifest's layer thickness, else the store's layer spacing (as stats)."""
    v = header.get("manifest", {}).get("layer_thickness_um")
    if isinstance(v, (int, float)) and math.isfinite(v) and v > 0:
        return float(v)
    return header["layer_spacing_mm"] * 1000.0


def tolerance_um(header):
    """The metric uncertainty and its source, in stats' order of preference."""
    def positive(d, key):
        v = d.get(key) if isinstance(d, dict) else None
        return float(v) if isinstance(v, (int, float)) and math.isfinite(v) and v > 0 else None

    cal = header.get("calibration", {})
    if (v := positive(cal, "metric_error_um")) is not None:
        return v, "calibration metric_error_um"
    if (v := positive(cal, "z_error_um")) is not None:
        return 2.0 * v, "2 x calibration z_error_um"
    # Z^2 (interp + reproj) / (B f), the manifest calibration's pointwise Z error.
    m = header.get("manifest", {}).get("calibration", {})
    try:
        z = (m["working_distance_mm"] ** 2
             * (m.get("interpolation_error_px", 0.063) + m["reprojection_error_px"])
             / (m["baseline_mm"] * m["focal_length_px"]) * 1000.0)
        if math.isfinite(z) and z > 0:
            return 2.0 * z, "2 x Z error of the manifest's calibration"
    except (KeyError, TypeError, ZeroDivisionError):
        pass
    return DEFAULT_TOLERANCE_UM, "default (+-12 um, Table 3.1)"


# ------------------------------------------------------------------------------------------
# Per-layer reduction (the Dask part)


def summary_values(values):
    """count, mean, std (population), 1st and 99th percentile (numpy's linear, as stats)."""
    if values.size == 0:
        return [0.0, math.nan, math.nan, math.nan, math.nan]
    p1, p99 = np.percentile(values, [1.0, 99.0])
    return [float(values.size), values.mean(), values.std(), p1, p99]


# The layout of one layer's row of numbers, as layer_row fills it.
ROW = ["part_nodes"]
ROW += [f"{m}.{r}.{s}" for m in SPLIT_METRICS for r in ("part", "powder") for s in SUMMARY_STATS]
ROW += [f"height.part.{s}" for s in SUMMARY_STATS]
ROW += ["outside.part", "total.part", "outside.powder", "total.powder"]


def layer_row(t, d, f, h, g, nominal_um, tol_um):
    """One layer's numbers (ROW) from its slabs, each of shape (1, ny, nx), mm."""
    part = g[0] != 0
    row = [float(part.sum())]

    def um(slab):
        # mm -> um in float32 first, then float64: the values stats sums and sorts.
        return (slab[0] * np.float32(1000.0)).astype(np.float64)

    t_um = um(t)
    for slab in (t, d, f):
        v = um(slab) if slab is not t else t_um
        known = np.isfinite(v)
        row += summary_values(v[known & part]) + summary_values(v[known & ~part])
    h_um = um(h)
    row += summary_values(h_um[np.isfinite(h_um) & part])
    known = np.isfinite(t_um)
    outside = known & (np.abs(t_um - nominal_um) > tol_um)
    row += [float((outside & part).sum()), float((known & part).sum()),
            float((outside & ~part).sum()), float((known & ~part).sum())]
    return np.asarray(row, dtype=np.float64)[None, :]


def check_record(layer, slabs, expected):
    """The values read are those the layer's record names: a missing chunk (read as fill
    NaN) or one replaced while we read is an error, as in stereoct's own reader."""
    for name, slab in zip(CHANNELS, slabs):
        want = (expected or {}).get(name)
        data = slab if slab.dtype == np.uint8 else slab.astype("<f4")
        got = f"{google_crc32c.value(np.ascontiguousarray(data).tobytes()):08x}"
        if want is not None and got != want:
            raise ValueError(f"layer {layer}, channel {name}: the values' crc32c {got} is "
                             f"not the record's {want} (a chunk missing or rewritten)")


def layer_rows_lazy(store, nominal_um, tol_um):
    """A lazy (layers, len(ROW)) array of the store's listed layers, one block per layer."""
    layers, checksums = store["layers"], store["checksums"]
    z = [layer - store["header"].get("first_layer", 1) for layer in layers]
    if not z:
        return np.zeros((0, len(ROW)))  # no complete layer yet: nothing to read
    slabs = []
    for name in CHANNELS:
        a = da.from_zarr(store["arrays"][name])
        # Whole-layer blocks: exact percentiles need a layer's values together.
        slabs.append(a[z].rechunk((1, -1, -1)))

    def block(*slabs, block_id):
        k = block_id[0]
        check_record(layers[k], slabs, checksums[k])
        return layer_row(*slabs, nominal_um, tol_um)

    return da.map_blocks(
        block, *slabs, dtype=np.float64, drop_axis=2, chunks=((1,) * len(z), (len(ROW),)),
    )


def layer_dicts(rows, header, layers, nominal_um):
    """The per-layer statistics in the form of `stereoct stats --json`'s "layers"."""
    nx, ny = header["grid"]["nx"], header["grid"]["ny"]
    first = header.get("first_layer", 1)
    out = []
    for layer, values in zip(layers, rows):
        r = dict(zip(ROW, values.tolist()))

        def summary(prefix):
            s = {k: r[f"{prefix}.{k}"] for k in SUMMARY_STATS}
            s["count"] = int(s["count"])
            return {k: (None if isinstance(v, float) and math.isnan(v) else v)
                    for k, v in s.items()}

        def fraction(outside, total):
            return outside / total if total else 0.0

        n = layer - first + 1
        l = {"layer": layer, "n": n, "part_fraction": r["part_nodes"] / max(nx * ny, 1)}
        for m in SPLIT_METRICS:
            l[m] = {"part": summary(f"{m}.part"), "powder": summary(f"{m}.powder")}
        l["height_part"] = summary("height.part")
        l["nominal_height_um"] = n * nominal_um
        mean_h = l["height_part"]["mean"]
        l["height_drift_um"] = None if mean_h is None else mean_h - l["nominal_height_um"]
        l["thickness_outside"] = fraction(r["outside.part"] + r["outside.powder"],
                                          r["total.part"] + r["total.powder"])
        l["thickness_outside_part"] = fraction(r["outside.part"], r["total.part"])
        l["thickness_outside_powder"] = fraction(r["outside.powder"], r["total.powder"])
        out.append(l)
    return out


# ------------------------------------------------------------------------------------------
# Per build and per fleet (a few numbers per layer: plain numpy)


def trend(x, y):
    """Least-squares slope of y against x; None with fewer than two distinct x."""
    if len(x) < 2 or np.ptp(x) == 0:
        return None
    return float(np.polyfit(x, y, 1)[0])


def build_summary(layers, nominal_um):
    """Per metric: layers with a value, mean and std over them, trend per layer and per mm
    of nominal build height."""
    out = {}
    for key, (_, pick) in BUILD_METRICS.items():
        pairs = [(l["layer"], pick(l)) for l in layers if pick(l) is not None]
        x = np.array([p[0] for p in pairs], dtype=np.float64)
        y = np.array([p[1] for p in pairs], dtype=np.float64)
        slope = trend(x, y)
        out[key] = {
            "layers": len(pairs),
            "mean": float(y.mean()) if len(y) else None,
            "std": float(y.std()) if len(y) else None,
            "slope_per_layer": slope,
            "slope_per_mm": None if slope is None else slope * 1000.0 / nominal_um,
        }
    return out


def robust_z(values):
    """(median, robust sigma, z per value) of values where None means missing."""
    known = np.array([v for v in values if v is not None], dtype=np.float64)
    if len(known) == 0:
        return None, None, [None] * len(values)
    median = float(np.median(known))
    sigma = MAD_TO_SIGMA * float(np.median(np.abs(known - median)))

    def z(v):
        if v is None:
            return None
        if sigma == 0:
            return 0.0 if v == median else None
        return (v - median) / sigma

    return median, sigma, [z(v) for v in values]


def fleet_comparison(builds, threshold):
    """Fleet medians and robust sigmas per metric, and each build's deviations (set on the
    builds as "deviation" and "flagged")."""
    fleet = {}
    for b in builds:
        b["deviation"], b["flagged"] = {}, []
    for key in BUILD_METRICS:
        fleet[key] = {}
        for stat in ("mean", "slope_per_mm"):
            median, sigma, zs = robust_z([b["summary"][key][stat] for b in builds])
            fleet[key][stat] = {"median": median, "robust_sigma": sigma}
            for b, z in zip(builds, zs):
                b["deviation"].setdefault(key, {})[stat] = z
                if z is not None and abs(z) > threshold:
                    b["flagged"].append({"metric": key, "stat": stat, "sigmas": z})
    return fleet


def compute_rows(stores, lazy):
    """Computes every store's rows in one graph; a chunk that cannot be read (damaged,
    unreachable) is a StoreError naming its store."""
    try:
        return dask.compute(*lazy)
    except Exception:
        # The error does not say which store it came from: find it, one store at a time.
        for store, rows in zip(stores, lazy):
            try:
                dask.compute(rows)
            except Exception as e:
                raise StoreError(f"{store['url']}: cannot be read "
                                 f"({type(e).__name__}: {e})") from None
        raise


def analyse(urls, threshold):
    """Everything the outputs show, for the stores at `urls` (StoreError on a bad one)."""
    stores = [open_store(u) for u in urls]
    lazy = []
    for s in stores:
        s["nominal_um"] = nominal_layer_um(s["header"])
        s["tolerance"] = tolerance_um(s["header"])
        lazy.append(layer_rows_lazy(s, s["nominal_um"], s["tolerance"][0]))
    rows = compute_rows(stores, lazy)
    builds = []
    for s, r in zip(stores, rows):
        h = s["header"]
        layers = layer_dicts(r, h, s["layers"], s["nominal_um"])
        builds.append({
            "store": s["url"],
            "name": h.get("manifest", {}).get("name", ""),
            "first_layer": h.get("first_layer", 1),
            "nominal_layer_um": s["nominal_um"],
            "tolerance_um": s["tolerance"][0],
            "tolerance_source": s["tolerance"][1],
            "summary": build_summary(layers, s["nominal_um"]),
            "layers": layers,
        })
    fleet = fleet_comparison(builds, threshold)
    return {"threshold_sigmas": threshold, "builds": builds, "fleet": fleet}


# ------------------------------------------------------------------------------------------
# Output


def fmt(v, spec="{:.1f}"):
    return "-" if v is None else spec.format(v)


def to_text(result, by_layer):
    """Tables with one row per build: mean, std and trend of each metric over the build's
    layers and the deviations from the fleet; then, with by_layer, each build's layers."""
    builds = result["builds"]
    width = max(len("store"), *(len(b["store"]) for b in builds))
    out = io.StringIO()

    def table(title, cell):
        out.write(f"{title}\n{'store':<{width}}")
        out.write("".join(f" {label:>13}" for label, _ in BUILD_METRICS.values()) + "\n")
        for b in builds:
            out.write(f"{b['store']:<{width}}")
            out.write("".join(f" {cell(b, k):>13}" for k in BUILD_METRICS) + "\n")
        out.write("\n")

    def scaled(b, k, stat):
        # The share outside the tolerance reads better in per cent.
        v = b["summary"][k][stat]
        return None if v is None else v * (100.0 if k == "thickness_outside_fraction" else 1)

    for b in builds:
        out.write(f"{b['store']}: {b['name'] or 'build'}, {len(b['layers'])} layers, "
                  f"nominal {b['nominal_layer_um']:.1f} um, tolerance "
                  f"+-{b['tolerance_um']:.1f} um\n")
    out.write("\n")
    table("mean over the layers (um; T out in %)", lambda b, k: fmt(scaled(b, k, "mean")))
    table("std over the layers", lambda b, k: fmt(scaled(b, k, "std")))
    table("trend per mm of nominal build height (um/mm; T out in %/mm)",
          lambda b, k: fmt(scaled(b, k, "slope_per_mm")))
    table("from the fleet median in robust sigmas: mean (trend)",
          lambda b, k: f"{fmt(b['deviation'][k]['mean'], '{:+.1f}')} "
                       f"({fmt(b['deviation'][k]['slope_per_mm'], '{:+.1f}')})")
    if by_layer:
        for b in builds:
            out.write(f"{b['store']}\n{'layer':>5} {'T part':>7} {'T pow':>7} "
                      f"{'D part':>7} {'F part':>7} {'H drift':>8} {'T out %':>7}\n")
            for l in b["layers"]:
                out.write(f"{l['layer']:>5} {fmt(l['thickness']['part']['mean']):>7} "
                          f"{fmt(l['thickness']['powder']['mean']):>7} "
                          f"{fmt(l['densification']['part']['mean']):>7} "
                          f"{fmt(l['fused_thickness']['part']['mean']):>7} "
                          f"{fmt(l['height_drift_um']):>8} "
                          f"{100.0 * l['thickness_outside']:>7.1f}\n")
            out.write("\n")
    flagged = [(b, f) for b in builds for f in b["flagged"]]
    if len(builds) < 3:
        out.write("fleet: fewer than 3 builds, no build can be told apart\n")
    elif not flagged:
        out.write(f"fleet: no build beyond {result['threshold_sigmas']:g} robust sigmas\n")
    for b, f in flagged:
        what = "mean" if f["stat"] == "mean" else "trend"
        out.write(f"flagged: {b['store']}: {BUILD_METRICS[f['metric']][0]} {what} "
                  f"{f['sigmas']:+.1f} robust sigmas from the fleet median\n")
    return out.getvalue()


def csv_num(v):
    # repr: the shortest text that reads back as the same float.
    return "" if v is None else repr(v) if isinstance(v, float) else str(v)


def to_csv(result, by_layer):
    """One row per build, or with by_layer one row per layer of every build with the
    columns of `stereoct stats --csv` after the store."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    if by_layer:
        stats = ("mean", "std", "p1", "p99")
        head = ["store", "layer", "n", "part_fraction", "nominal_height_um"]
        head += [f"height_part_{s}_um" for s in stats] + ["height_drift_um"]
        head += [f"{m}_{r}_{s}_um" for m in SPLIT_METRICS for r in ("part", "powder")
                 for s in stats]
        head += ["thickness_outside_fraction", "thickness_outside_part_fraction",
                 "thickness_outside_powder_fraction"]
        w.writerow(head)
        for b in result["builds"]:
            for l in b["layers"]:
                row = [b["store"], l["layer"], l["n"], l["part_fraction"],
                       l["nominal_height_um"]]
                row += [l["height_part"][s] for s in stats] + [l["height_drift_um"]]
                row += [l[m][r][s] for m in SPLIT_METRICS for r in ("part", "powder")
                        for s in stats]
                row += [l["thickness_outside"], l["thickness_outside_part"],
                        l["thickness_outside_powder"]]
                w.writerow([csv_num(v) for v in row])
        return out.getvalue()
    head = ["store", "name", "layers", "nominal_layer_um"]
    for k in BUILD_METRICS:
        head += [f"{k}_{s}" for s in ("mean", "std", "slope_per_layer", "slope_per_mm",
                                      "z_mean", "z_slope_per_mm")]
    head.append("flagged")
    w.writerow(head)
    for b in result["builds"]:
        row = [b["store"], b["name"], len(b["layers"]), b["nominal_layer_um"]]
        for k in BUILD_METRICS:
            s, dev = b["summary"][k], b["deviation"][k]
            row += [s["mean"], s["std"], s["slope_per_layer"], s["slope_per_mm"],
                    dev["mean"], dev["slope_per_mm"]]
        row = [csv_num(v) for v in row]
        row.append(";".join(f"{f['metric']}:{f['stat']}" for f in b["flagged"]))
        w.writerow(row)
    return out.getvalue()


def main(argv=None):
    p = argparse.ArgumentParser(
        description="Per-layer and per-build statistics of T, D, F and H across stereoct "
                    "stores (local paths or s3:// URLs), and each build's deviation from "
                    "the fleet median in robust sigmas.",
        epilog="s3:// URLs use AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION and "
               "AWS_ENDPOINT_URL. Exit 0 on success (flagged builds included), 1 when an "
               "input is not a readable store, 2 on a usage error.")
    p.add_argument("stores", nargs="+", metavar="STORE_OR_URL",
                   help="a store written by `stereoct ingest`: a path or s3://bucket/key")
    fmt_group = p.add_mutually_exclusive_group()
    fmt_group.add_argument("--json", action="store_true",
                           help="print everything as JSON (per-layer rows with --by-layer)")
    fmt_group.add_argument("--csv", action="store_true",
                           help="print CSV: one row per build, or per layer with --by-layer")
    p.add_argument("--by-layer", action="store_true",
                   help="also give every layer's statistics (as `stereoct stats --json`)")
    p.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD, metavar="SIGMAS",
                   help="flag a build whose mean or trend lies more than this many robust "
                        f"sigmas from the fleet median (default {DEFAULT_THRESHOLD})")
    args = p.parse_args(argv)
    if not args.threshold > 0:
        p.error("--threshold must be positive")
    try:
        result = analyse(args.stores, args.threshold)
    except StoreError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if args.json:
        if not args.by_layer:
            for b in result["builds"]:
                del b["layers"]
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
    elif args.csv:
        sys.stdout.write(to_csv(result, args.by_layer))
    else:
        sys.stdout.write(to_text(result, args.by_layer))
    return 0


if __name__ == "__main__":
    sys.exit(main())
