"""A store written by `stereoct ingest` from a synthetic build, read by zarr-python and
ome-zarr-py, and its resampling compared with scipy's cubic griddata on the same points.

tests/run.sh writes the build and the store and sets STEREOCT_TEST_BUILD and
STEREOCT_TEST_BUILD_STORE.
"""

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest
import tifffile
import zarr
from scipy.interpolate import griddata
from scipy.spatial import cKDTree

NX, NY = 425, 316
SPACING = 0.24


def env_path(name: str) -> Path:
    value = os.environ.get(name)
    if not value:
        pytest.fail(f"{name} is not set (tests/run.sh sets it)")
    return Path(value)


@pytest.fixture(scope="module")
def build() -> Path:
    return env_path("STEREOCT_TEST_BUILD")


@pytest.fixture(scope="module")
def store() -> Path:
    return env_path("STEREOCT_TEST_BUILD_STORE")


def read_points(path: Path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    names = [n.strip().strip('"') for n in rows[0]]
    col = {n: k for k, n in enumerate(names)}
    data = np.array(rows[1:], dtype=np.float64)
    keep = data[:, col["sigma"]] >= 0
    return data[keep][:, [col["X"], col["Y"]]], data[keep][:, col["Z"]]


def test_zarr_python_sees_shape_scale_and_values(store):
    root = zarr.open_group(store, mode="r")
    attrs = root.attrs["stereoct"]
    assert attrs["layers"] == [1, 2, 3]
    for name in ["unfused", "fused", "thickness", "densification", "fused_thickness", "height"]:
        arr = root[f"{name}/0"]
        assert arr.shape == (3, NY, NX)
        assert arr.dtype == np.float32
        ms = root[name].attrs["ome"]["multiscales"][0]
        assert [a["name"] for a in ms["axes"]] == ["z", "y", "x"]
        assert all(a["unit"] == "millimeter" for a in ms["axes"])
        scale = ms["datasets"][0]["coordinateTransformations"][0]["scale"]
        assert scale == pytest.approx([0.06, 0.24, 0.24])
    geo = root["geometry/0"]
    assert geo.dtype == np.uint8 and geo.shape == (3, NY, NX)
    # The metrics are the formulas of the stored surfaces, read back independently.
    u = root["unfused/0"][:].astype(np.float64)
    f = root["fused/0"][:].astype(np.float64)
    t = root["thickness/0"][:]
    d = root["densification/0"][:]
    h = root["height/0"][:]
    np.testing.assert_allclose(d, u - f, atol=1e-6)
    np.testing.assert_allclose(t[1], u[1] - f[0] + 0.060, atol=1e-6)
    ft = root["fused_thickness/0"][:].astype(np.float64)
    np.testing.assert_allclose(ft, t.astype(np.float64) - d, atol=1e-6)
    np.testing.assert_allclose(h, np.cumsum(ft, axis=0), atol=1e-5)
    # Where the surfaces are known, H telescopes to Zf_N - Zf_0 + N dZ (Zf_0 = 0 here).
    known = np.all(np.isfinite(u) & np.isfinite(f), axis=0)
    np.testing.assert_allclose(h[2][known], (f[2] + 3 * 0.06)[known], atol=1e-5)
    # Parts are fused lower than the powder: mean D inside parts is 50-200 um.
    part = geo[1] != 0
    assert 0.05 < np.nanmean(d[1][part]) < 0.2
    assert abs(np.nanmean(d[1][~part])) < 0.01


def test_ome_zarr_reader_sees_millimetre_scale(store):
    from ome_zarr.io import parse_url
    from ome_zarr.reader import Reader

    nodes = list(Reader(parse_url(str(store / "thickness")))())
    assert nodes, "ome-zarr found no image"
    ms = nodes[0].metadata
    assert [a["name"] for a in ms["axes"]] == ["z", "y", "x"]
    transforms = ms["coordinateTransformations"][0]
    assert transforms[0]["scale"] == pytest.approx([0.06, 0.24, 0.24])
    assert nodes[0].data[0].shape == (3, NY, NX)


def test_cubic_resampling_at_least_as_accurate_as_scipy(build, store):
    root = zarr.open_group(store, mode="r")
    gx = np.arange(NX) * SPACING
    gy = np.arange(NY) * SPACING
    X, Y = np.meshgrid(gx, gy)
    for what in ["unfused", "fused"]:
        xy, z = read_points(build / "layers" / f"0002-{what}.csv")
        ref = griddata(xy, z, (X, Y), method="cubic")
        truth = tifffile.imread(build / "truth" / f"0002-{what}.tif").astype(np.float64)
        ours = root[f"{what}/0"][1].astype(np.float64)
        both = np.isfinite(ref) & np.isfinite(ours)
        rms_ref = np.sqrt(np.mean((ref[both] - truth[both]) ** 2)) * 1000
        rms_ours = np.sqrt(np.mean((ours[both] - truth[both]) ** 2)) * 1000
        print(f"{what}: stereoct rms {rms_ours:.3f} um, scipy cubic rms {rms_ref:.3f} um")
        # Stated bound: no worse than scipy's error plus 2 % (and below 6 um outright).
        assert rms_ours <= rms_ref * 1.02, (rms_ours, rms_ref)
        assert rms_ours < 6.0
        # "No data" only where the point cloud has a gap: a fully covered node has about
        # 13 points within 0.5 mm; a node left NaN must have clearly fewer.
        nan_nodes = np.argwhere(~np.isfinite(ours))
        if len(nan_nodes):
            tree = cKDTree(xy)
            pts = np.c_[gx[nan_nodes[:, 1]], gy[nan_nodes[:, 0]]]
            counts = np.array([len(c) for c in tree.query_ball_point(pts, 0.5)])
            assert counts.max() <= 10, counts.max()
        assert np.mean(~np.isfinite(ours)) < 0.02


def test_zarr_python_sees_one_shard_of_tiles_per_layer_and_reads_across_tiles(store):
    root = zarr.open_group(store, mode="r")
    arr = root["thickness/0"]
    # A layer is one shard of whole 256-node tiles; zarr-python's own sharding reader.
    assert arr.shards == (1, 512, 512)
    assert arr.chunks == (1, 256, 256)
    assert sorted(p.name for p in (store / "thickness/0/c/1").rglob("*") if p.is_file()) == ["0"]
    whole = arr[1]
    # Windows across the tile edges at 256 read as the same nodes of the whole layer.
    np.testing.assert_array_equal(arr[1, 250:262, 250:262], whole[250:262, 250:262])
    np.testing.assert_array_equal(arr[0:3, 255:257, 0:NX], root["thickness/0"][:][:, 255:257, :])
    # Each tile's crc32c in the layer's record is that of the values zarr-python reads.
    import google_crc32c

    rec = root["records/2"].attrs["stereoct"]["tiles"]
    assert rec["edge"] == 256
    sums = rec["levels"]["0"]["thickness"]
    assert len(sums) == 4
    for k, (j, i) in enumerate([(0, 0), (0, 256), (256, 0), (256, 256)]):
        tile = np.ascontiguousarray(whole[j : j + 256, i : i + 256]).astype("<f4")
        assert sums[k] == f"{google_crc32c.value(tile.tobytes()):08x}", k
