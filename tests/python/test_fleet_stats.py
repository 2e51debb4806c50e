"""samples/fleet_stats.py against `stereoct stats` on a small fleet of stores.

The fixture writes four 4-layer synthetic builds with STEREOCT_BIN (tests/run.sh sets it):
three ordinary ones (seeds 3, 5 and 7, one with more holes) and one whose platform drops
72 um a layer instead of 60 (a machine out of adjustment: every T is 12 um thicker while
the nominal layer stays 60 um). The s3:// test serves stores from a moto S3 server on
127.0.0.1 that it starts itself.
"""

import csv
import importlib.util
import io
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

SCRIPT = Path(__file__).resolve().parents[2] / "samples" / "fleet_stats.py"
LAYERS = 4
# The script and stats sum the same float32 values in float64 in different orders.
REL = 1e-9


def stereoct_bin() -> str:
    value = os.environ.get("STEREOCT_BIN")
    if not value:
        pytest.fail("STEREOCT_BIN is not set (tests/run.sh sets it)")
    return value


def run_script(*args, env=None, check=True):
    r = subprocess.run([sys.executable, str(SCRIPT), *map(str, args)],
                       capture_output=True, text=True, env=env)
    if check and r.returncode != 0:
        pytest.fail(f"fleet_stats.py {args} exited {r.returncode}: {r.stderr}")
    return r


def make_store(bin_, work: Path, name: str, seed: int, extra=(), platform_drop_um=None):
    build = work / name
    subprocess.run([bin_, "synth", "--out", build, "--layers", str(LAYERS), "--seed",
                    str(seed), "--no-images", "--surfaces", "tiff", *extra],
                   check=True, capture_output=True)
    if platform_drop_um is not None:
        toml = build / "build.toml"
        text, n = re.subn(r"(?m)^platform_drop_um = .*$",
                          f"platform_drop_um = {platform_drop_um}", toml.read_text())
        assert n == 1, "synth's build.toml has no platform_drop_um line"
        toml.write_text(text)
    store = work / f"{name}.zarr"
    subprocess.run([bin_, "ingest", build, "--out", store], check=True, capture_output=True)
    return store


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """(ordinary stores, the drifting store)."""
    bin_ = stereoct_bin()
    work = tmp_path_factory.mktemp("fleet")
    ordinary = [
        make_store(bin_, work, "m1", 3),
        make_store(bin_, work, "m2", 5, extra=["--hole-fraction", "0.03"]),
        make_store(bin_, work, "m3", 7),
    ]
    drifting = make_store(bin_, work, "m4", 9, platform_drop_um=72.0)
    return ordinary, drifting


@pytest.fixture(scope="module")
def stores(fleet):
    ordinary, drifting = fleet
    return ordinary + [drifting]


@pytest.fixture(scope="module")
def result(stores):
    return json.loads(run_script(*stores, "--json", "--by-layer").stdout)


@pytest.fixture(scope="module")
def stats(stores):
    """`stereoct stats --json` of each store, by store path."""
    out = {}
    for s in stores:
        r = subprocess.run([stereoct_bin(), "stats", "--json", s], check=True,
                           capture_output=True, text=True)
        out[str(s)] = json.loads(r.stdout)
    return out


def assert_same(ours, theirs, where):
    """Recursive comparison: every key of `theirs` is in `ours`, numbers to REL."""
    if isinstance(theirs, dict):
        for k, v in theirs.items():
            assert k in ours, f"{where}: no {k}"
            assert_same(ours[k], v, f"{where}.{k}")
    elif isinstance(theirs, bool) or not isinstance(theirs, (int, float)):
        assert ours == theirs, f"{where}: {ours!r} != {theirs!r}"
    else:
        assert ours is not None, f"{where}: None, stats has {theirs}"
        assert ours == pytest.approx(theirs, rel=REL, abs=1e-9), where


def test_per_layer_numbers_equal_stereoct_stats(result, stats):
    assert len(result["builds"]) == 4
    for b in result["builds"]:
        st = stats[b["store"]]
        for key in ("name", "first_layer", "nominal_layer_um", "tolerance_um",
                    "tolerance_source"):
            assert_same(b[key], st[key], key)
        assert [l["layer"] for l in b["layers"]] == [l["layer"] for l in st["layers"]]
        assert len(b["layers"]) == LAYERS
        for ours, theirs in zip(b["layers"], st["layers"]):
            assert_same(ours, theirs, f"{b['store']} layer {theirs['layer']}")
            # Counts are exact, and the split covers every measured node.
            assert ours["thickness"]["part"]["count"] == theirs["thickness"]["part"]["count"]
            assert ours["thickness"]["part"]["count"] > 0
            assert ours["thickness"]["powder"]["count"] > 0


def slope(x, y):
    x, y = np.asarray(x, float), np.asarray(y, float)
    return float(((x - x.mean()) * (y - y.mean())).sum() / ((x - x.mean()) ** 2).sum())


# The per-layer figure each summary metric follows, read from stats' JSON.
PICK = {
    "thickness_part_um": lambda l: l["thickness"]["part"]["mean"],
    "thickness_powder_um": lambda l: l["thickness"]["powder"]["mean"],
    "densification_part_um": lambda l: l["densification"]["part"]["mean"],
    "fused_thickness_part_um": lambda l: l["fused_thickness"]["part"]["mean"],
    "height_drift_um": lambda l: l["height_drift_um"],
    "thickness_outside_fraction": lambda l: l["thickness_outside"],
}


def test_build_summary_recomputed_from_stats_rows(result, stats):
    for b in result["builds"]:
        st = stats[b["store"]]
        assert set(b["summary"]) == set(PICK)
        x = [l["layer"] for l in st["layers"]]
        for key, pick in PICK.items():
            y = [pick(l) for l in st["layers"]]
            s = b["summary"][key]
            assert s["layers"] == LAYERS
            assert s["mean"] == pytest.approx(sum(y) / len(y), rel=REL)
            assert s["std"] == pytest.approx(
                math.sqrt(sum((v - sum(y) / len(y)) ** 2 for v in y) / len(y)), rel=1e-7)
            assert s["slope_per_layer"] == pytest.approx(slope(x, y), rel=1e-7, abs=1e-9)
            # Per mm of nominal build height: 60 um layers, so 1000 / 60 layers a mm.
            assert s["slope_per_mm"] == pytest.approx(
                slope(x, y) * 1000.0 / st["nominal_layer_um"], rel=1e-7, abs=1e-9)


def test_fleet_deviation_flags_the_drifting_store(result, fleet, stats):
    ordinary, drifting = fleet
    builds = {b["store"]: b for b in result["builds"]}
    # Robust sigmas recomputed from stats' per-layer means of T in powder.
    means = {s: np.mean([l["thickness"]["powder"]["mean"] for l in stats[s]["layers"]])
             for s in builds}
    median = float(np.median(list(means.values())))
    sigma = 1.4826 * float(np.median([abs(v - median) for v in means.values()]))
    fleet_t = result["fleet"]["thickness_powder_um"]["mean"]
    assert fleet_t["median"] == pytest.approx(median, rel=REL)
    assert fleet_t["robust_sigma"] == pytest.approx(sigma, rel=1e-7)
    for s, b in builds.items():
        z = b["deviation"]["thickness_powder_um"]["mean"]
        assert z == pytest.approx((means[s] - median) / sigma, rel=1e-6)
    # 12 um more platform drop: T in powder about 12 um thicker, far outside the fleet.
    d = builds[str(drifting)]
    assert means[str(drifting)] - median == pytest.approx(12.0, abs=2.0)
    assert d["deviation"]["thickness_powder_um"]["mean"] > 3.5
    flagged = {(f["metric"], f["stat"]) for f in d["flagged"]}
    assert ("thickness_powder_um", "mean") in flagged
    assert ("height_drift_um", "mean") in flagged
    for s in ordinary:
        assert abs(builds[str(s)]["deviation"]["thickness_powder_um"]["mean"]) < 3.5
        assert not any(f["metric"] in ("thickness_powder_um", "height_drift_um")
                       and f["stat"] == "mean" for f in builds[str(s)]["flagged"])
    # The table says so in words.
    text = run_script(*[str(s) for s in builds]).stdout
    assert re.search(rf"flagged: {re.escape(str(drifting))}: T powder mean \+\d+\.\d "
                     "robust sigmas", text)
    for s in ordinary:
        assert f"flagged: {s}: T powder mean" not in text


def test_csv_rows_match_json_and_stats_csv(stores, result):
    builds = {b["store"]: b for b in result["builds"]}
    rows = list(csv.DictReader(io.StringIO(run_script(*stores, "--csv").stdout)))
    assert [r["store"] for r in rows] == [str(s) for s in stores]
    for r in rows:
        b = builds[r["store"]]
        assert int(r["layers"]) == LAYERS
        for key in PICK:
            assert float(r[f"{key}_mean"]) == pytest.approx(b["summary"][key]["mean"],
                                                            rel=1e-5)
            assert float(r[f"{key}_z_mean"]) == pytest.approx(
                b["deviation"][key]["mean"], rel=1e-5, abs=1e-5)
        assert ("thickness_powder_um:mean" in r["flagged"]) == bool(
            any(f["metric"] == "thickness_powder_um" and f["stat"] == "mean"
                for f in b["flagged"]))
    # Per layer: the columns and values of `stereoct stats --csv`, after the store.
    ours = list(csv.reader(io.StringIO(run_script(*stores, "--csv", "--by-layer").stdout)))
    assert ours[0][0] == "store"
    start = 1
    for s in stores:
        theirs = list(csv.reader(io.StringIO(subprocess.run(
            [stereoct_bin(), "stats", "--csv", s], check=True, capture_output=True,
            text=True).stdout)))
        assert ours[0][1:] == theirs[0]
        for a, b in zip(ours[start:start + LAYERS], theirs[1:], strict=True):
            assert a[0] == str(s)
            for col, x, y in zip(theirs[0], a[1:], b):
                # stats --csv prints 4 decimals (6 for fractions).
                assert float(x) == pytest.approx(float(y), abs=6e-5), (s, col)
        start += LAYERS
    assert len(ours) == start


def copy_store(src, dst, chunks=None, shards=None, layers=None):
    """A copy of a store through zarr-python, its arrays rechunked, and with another list
    of complete layers when `layers` is given."""
    a = zarr.open_group(src, mode="r")
    attrs = a.attrs.asdict()
    if layers is not None:
        attrs["stereoct"]["layers"] = layers
    b = zarr.open_group(dst, mode="w", zarr_format=3, attributes=attrs)
    for name, group in a.groups():
        g = b.create_group(name, attributes=group.attrs.asdict())
        if name == "records":
            for layer, record in group.groups():
                g.create_group(layer, attributes=record.attrs.asdict())
            continue
        arr = group["0"]
        out = g.create_array("0", shape=arr.shape, dtype=arr.dtype,
                             chunks=chunks or arr.chunks, shards=shards,
                             fill_value=arr.fill_value)
        out[:] = arr[:]
    return b


def test_tiled_and_sharded_copy_gives_the_same_numbers(fleet, result, tmp_path):
    """Stores chunked in tiles (inside shards) are rechunked into layer slabs: the numbers
    are those of the one-chunk-a-layer store."""
    src = fleet[0][0]
    dst = tmp_path / "tiled.zarr"
    copy = copy_store(src, dst, chunks=(1, 128, 128), shards=(2, 384, 512))
    assert copy["thickness/0"].chunks == (1, 128, 128)
    tiled = json.loads(run_script(dst, "--json", "--by-layer").stdout)["builds"][0]
    original = next(x for x in result["builds"] if x["store"] == str(src))
    for ours, theirs in zip(tiled["layers"], original["layers"], strict=True):
        assert_same(ours, theirs, f"tiled layer {theirs['layer']}")
    assert_same(tiled["summary"], original["summary"], "tiled summary")


def test_only_listed_layers_count(fleet, result, tmp_path):
    """Layers the store does not list as complete (an append in progress) are not read; a
    store with none has no values, and the others are still compared."""
    src = fleet[0][0]
    original = next(x for x in result["builds"] if x["store"] == str(src))
    partial, empty = tmp_path / "partial.zarr", tmp_path / "empty.zarr"
    copy_store(src, partial, layers=[1, 2, 3])
    copy_store(src, empty, layers=[])
    out = json.loads(run_script(partial, empty, *fleet[0][1:], "--json", "--by-layer").stdout)
    p, e = out["builds"][:2]
    assert [l["layer"] for l in p["layers"]] == [1, 2, 3]
    assert p["layers"] == original["layers"][:3]
    y = [l["thickness"]["powder"]["mean"] for l in original["layers"][:3]]
    assert p["summary"]["thickness_powder_um"]["mean"] == pytest.approx(np.mean(y), rel=REL)
    assert e["layers"] == []
    assert all(s["layers"] == 0 and s["mean"] is None and s["slope_per_mm"] is None
               for s in e["summary"].values())
    assert all(v["mean"] is None for v in e["deviation"].values())
    assert all(v["mean"] is not None for v in out["builds"][2]["deviation"].values())


def load_module():
    spec = importlib.util.spec_from_file_location("fleet_stats", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_layer_without_parts_has_no_part_values():
    """Empty sets give None (stats' JSON has no NaN), and fractions over no node are 0."""
    fs = load_module()
    ny, nx = 3, 4
    t = np.full((1, ny, nx), 0.080, np.float32)  # 80 um: outside 60 +- 12
    t[0, 0, 0] = np.nan
    g = np.zeros((1, ny, nx), np.uint8)
    row = fs.layer_row(t, t * 0, t, t * 0 + 0.5, g, 60.0, 12.0)
    header = {"grid": {"nx": nx, "ny": ny}, "first_layer": 1}
    (l,) = fs.layer_dicts(row, header, [1], 60.0)
    assert l["part_fraction"] == 0.0
    assert l["thickness"]["part"] == {"count": 0, "mean": None, "std": None, "p1": None,
                                      "p99": None}
    assert l["height_part"]["mean"] is None and l["height_drift_um"] is None
    assert l["thickness"]["powder"]["count"] == ny * nx - 1
    assert l["thickness"]["powder"]["mean"] == pytest.approx(80.0, rel=1e-6)
    assert l["thickness_outside"] == 1.0 and l["thickness_outside_powder"] == 1.0
    assert l["thickness_outside_part"] == 0.0
    # Exactly on the tolerance is inside (stats counts |T - nominal| > tol).
    row = fs.layer_row(np.full((1, 1, 2), 0.072, np.float32), *[np.zeros((1, 1, 2),
                       np.float32)] * 3, np.ones((1, 1, 2), np.uint8), 60.0,
                       float(np.float32(0.072) * np.float32(1000.0)) - 60.0)
    (l,) = fs.layer_dicts(row, {"grid": {"nx": 2, "ny": 1}, "first_layer": 1}, [1], 60.0)
    assert l["thickness_outside_part"] == 0.0 and l["part_fraction"] == 1.0


def test_not_a_store_is_an_error_naming_it(stores, tmp_path):
    missing = tmp_path / "missing.zarr"
    empty = tmp_path / "empty"
    empty.mkdir()
    plain = tmp_path / "plain.zarr"
    zarr.open_group(plain, mode="w", zarr_format=3, attributes={"other": 1})
    for bad in (missing, empty, plain):
        r = run_script(stores[0], bad, "--json", check=False)
        assert r.returncode == 1, r.stderr
        assert str(bad) in r.stderr and "not a stereoct store" in r.stderr
        assert r.stdout == "", "no half-written output"
    # A store with a channel gone names the store and the channel.
    broken = tmp_path / "broken.zarr"
    a = zarr.open_group(stores[0], mode="r")
    zarr.open_group(broken, mode="w", zarr_format=3, attributes=a.attrs.asdict())
    r = run_script(broken, check=False)
    assert r.returncode == 1 and str(broken) in r.stderr and "thickness" in r.stderr
    # Root attributes without a layer spacing, or of a format this script does not know.
    for name, change, says in (("spacing", "layer_spacing_mm", "layer_spacing_mm is None"),
                               ("future", "format_version", "format version 99 is not")):
        attrs = a.attrs.asdict()
        if change == "format_version":
            attrs["stereoct"]["format_version"] = 99
        else:
            del attrs["stereoct"][change]
        path = tmp_path / f"{name}.zarr"
        zarr.open_group(path, mode="w", zarr_format=3, attributes=attrs)
        r = run_script(path, check=False)
        assert r.returncode == 1 and f"{path}: " in r.stderr and says in r.stderr, r.stderr


def test_a_damaged_chunk_is_an_error_naming_the_store(fleet, tmp_path):
    """A flipped bit fails the chunk's crc32c: exit 1 naming the store, not a number."""
    import shutil

    src = fleet[0][1]
    bad = tmp_path / "damaged.zarr"
    shutil.copytree(src, bad)
    chunk = bad / "densification" / "0" / "c" / "2" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x10
    chunk.write_bytes(bytes(data))
    r = run_script(src, bad, "--json", check=False)
    assert r.returncode == 1, r.stderr
    assert f"{bad}: cannot be read" in r.stderr and "checksum" in r.stderr
    assert str(src) + ":" not in r.stderr and r.stdout == ""


def test_values_unlike_the_record_are_an_error(fleet, tmp_path):
    """A chunk gone (zarr reads it as fill NaN) or rewritten with valid chunk checksums
    but other values: the layer's record says so, and the store is named."""
    import shutil

    src = fleet[0][2]
    gone = tmp_path / "gone.zarr"
    shutil.copytree(src, gone)
    (gone / "height" / "0" / "c" / "1" / "0" / "0").unlink()
    changed = tmp_path / "changed.zarr"
    shutil.copytree(src, changed)
    arr = zarr.open_array(changed / "thickness" / "0", mode="r+")
    arr[2, 100, 100] = arr[2, 100, 100] + np.float32(0.001)
    for bad, layer, channel in ((gone, 2, "height"), (changed, 3, "thickness")):
        r = run_script(src, bad, check=False)
        assert r.returncode == 1, r.stderr
        assert f"{bad}: cannot be read" in r.stderr, r.stderr
        assert f"layer {layer}, channel {channel}" in r.stderr and "record" in r.stderr
        assert r.stdout == ""
    # A listed layer without a record is refused when the store is opened.
    shutil.rmtree(changed / "records" / "4")
    r = run_script(changed, check=False)
    assert r.returncode == 1 and f"{changed}: not a stereoct store (layer 4 is listed " \
        "without a record)" in r.stderr


def test_usage_errors_exit_2(stores):
    for args in ([], [stores[0], "--json", "--csv"], [stores[0], "--threshold", "0"],
                 [stores[0], "--no-such-flag"]):
        r = run_script(*args, check=False)
        assert r.returncode == 2, (args, r.stderr)
        assert "usage:" in r.stderr
    r = run_script("--help")
    assert "STORE_OR_URL" in r.stdout and "AWS_ENDPOINT_URL" in r.stdout


def test_s3_stores_give_the_local_numbers(s3_server, fleet, result):
    import boto3

    env = dict(os.environ, AWS_ACCESS_KEY_ID="fleet", AWS_SECRET_ACCESS_KEY="fleet-key",
               AWS_REGION="us-east-1", AWS_ENDPOINT_URL=s3_server)
    client = boto3.client("s3", endpoint_url=s3_server, region_name="us-east-1",
                          aws_access_key_id="fleet", aws_secret_access_key="fleet-key")
    client.create_bucket(Bucket="site")
    ordinary, drifting = fleet
    local = [ordinary[0], ordinary[1], ordinary[2], drifting]
    urls = []
    for store in local:
        prefix = f"machines/{store.name}"
        for path in store.rglob("*"):
            if path.is_file():
                client.upload_file(str(path), "site",
                                   f"{prefix}/{path.relative_to(store).as_posix()}")
        urls.append(f"s3://site/{prefix}")
    remote = json.loads(run_script(*urls, "--json", "--by-layer", env=env).stdout)
    by_store = {b["store"]: b for b in result["builds"]}
    for url, store, b in zip(urls, local, remote["builds"], strict=True):
        assert b["store"] == url
        here = dict(by_store[str(store)])
        # Same bytes, same computation: the same numbers, not just close ones.
        for key in ("layers", "summary", "deviation", "flagged", "tolerance_um", "name"):
            assert b[key] == here[key], (url, key)
    assert remote["fleet"] == result["fleet"]
    # A key that holds no store is named in the error.
    missing = "s3://site/machines/none.zarr"
    r = run_script(urls[0], missing, env=env, check=False)
    assert r.returncode == 1 and missing in r.stderr and r.stdout == ""
