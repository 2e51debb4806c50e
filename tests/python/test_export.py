"""`stereoct export` read back by the tools reviewers use: VTK's own XML reader and pyvista
(.vti), pynrrd (.nrrd / .nhdr), tifffile (ImageJ TIFF stack), numpy (raw + JSON sidecar),
and for Drishti a re-implementation of the checks its reader makes on a .pvl.nc and its
.001 slab file. Every value is compared with the store, read with zarr-python.

tests/run.sh sets STEREOCT_BIN (the release binary) and STEREOCT_TEST_BUILD_STORE (a store
ingested from a 3-layer synthetic build on a 425 x 316 grid).
"""

import json
import math
import os
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import zarr

FLOAT_CHANNELS = [
    "unfused",
    "fused",
    "thickness",
    "densification",
    "fused_thickness",
    "height",
]
ALL_CHANNELS = FLOAT_CHANNELS + ["geometry"]


def env_path(name: str) -> Path:
    value = os.environ.get(name)
    if not value:
        pytest.fail(f"{name} is not set (tests/run.sh sets it)")
    return Path(value)


@pytest.fixture(scope="module")
def binary() -> Path:
    return env_path("STEREOCT_BIN")


@pytest.fixture(scope="module")
def store() -> Path:
    return env_path("STEREOCT_TEST_BUILD_STORE")


@pytest.fixture(scope="module")
def root(store):
    return zarr.open_group(store, mode="r")


@pytest.fixture(scope="module")
def meta(root):
    attrs = root.attrs["stereoct"]
    grid = attrs["grid"]
    nz = len(attrs["layers"])
    assert attrs["layers"] == list(range(attrs["first_layer"], attrs["first_layer"] + nz))
    return {
        "nx": grid["nx"],
        "ny": grid["ny"],
        "nz": nz,
        "spacing": grid["spacing_mm"],
        "dz": attrs["layer_spacing_mm"],
        "origin": grid["origin_mm"],
        "first": attrs["first_layer"],
        "layers": attrs["layers"],
    }


def volume(root, channel: str) -> np.ndarray:
    return root[f"{channel}/0"][:]


def export(binary, store, *args, ok=True):
    p = subprocess.run(
        [str(binary), "export", str(store), *map(str, args)],
        capture_output=True,
        text=True,
    )
    if ok:
        assert p.returncode == 0, f"exit {p.returncode}: {p.stderr}"
    return p


def assert_same_float(got: np.ndarray, want: np.ndarray):
    """Exact equality, NaN where the store has no data."""
    assert got.shape == want.shape
    assert got.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_array_equal(got, want)


def span_mm(values: np.ndarray) -> tuple[float, float]:
    """The data's span rounded outward to 10 um, in mm: what u8/u16 exports map by default."""
    v = values[~np.isnan(values)].astype(np.float64)
    lo = math.floor(float(v.min()) * 1000.0 / 10.0) * 10.0
    hi = math.ceil(float(v.max()) * 1000.0 / 10.0) * 10.0
    return lo / 1000.0, hi / 1000.0


def assert_within_half_step(stored: np.ndarray, want: np.ndarray, lo: float, hi: float, top: int):
    """Integer p in 1..top means lo + (p - 1) * step; 0 means no data."""
    step = (hi - lo) / (top - 1)
    nan = np.isnan(want)
    assert nan.any(), "the test needs some no-data voxels"
    assert (stored[nan] == 0).all(), "no data must be stored as 0"
    p = stored[~nan].astype(np.float64)
    assert p.min() >= 1 and p.max() <= top
    back = lo + (p - 1) * step
    err = np.abs(back - want[~nan].astype(np.float64))
    assert err.max() <= step / 2 + 1e-7, (err.max(), step)


# ---------------------------------------------------------------------------------------
# VTK / pyvista


def vtk_read(path: Path):
    import vtk

    reader = vtk.vtkXMLImageDataReader()
    reader.SetFileName(str(path))
    reader.Update()
    assert reader.GetErrorCode() == 0
    return reader.GetOutput()


@pytest.mark.parametrize("gzip", [False, True])
def test_vti_read_by_vtk_equals_the_store(binary, store, root, meta, tmp_path, gzip):
    from vtk.util.numpy_support import vtk_to_numpy

    out = tmp_path / "all.vti"
    export(binary, store, "--format", "vti", "--out", out, *(["--gzip"] if gzip else []))
    image = vtk_read(out)
    nx, ny, nz = meta["nx"], meta["ny"], meta["nz"]
    assert image.GetExtent() == (0, nx - 1, 0, ny - 1, 0, nz - 1)
    assert image.GetSpacing() == pytest.approx((meta["spacing"], meta["spacing"], meta["dz"]))
    z0 = (meta["first"] - 1) * meta["dz"]
    assert image.GetOrigin() == pytest.approx((*meta["origin"], z0))
    pd = image.GetPointData()
    names = [pd.GetArrayName(i) for i in range(pd.GetNumberOfArrays())]
    assert names == ALL_CHANNELS
    for name in FLOAT_CHANNELS:
        got = vtk_to_numpy(pd.GetArray(name)).reshape(nz, ny, nx)
        assert_same_float(got, volume(root, name))
    geo = vtk_to_numpy(pd.GetArray("geometry")).reshape(nz, ny, nx)
    assert geo.dtype == np.uint8
    np.testing.assert_array_equal(geo, volume(root, "geometry"))


def test_vti_read_by_pyvista_with_a_layer_range(binary, store, root, meta, tmp_path):
    import pyvista as pv

    out = tmp_path / "sub.vti"
    export(
        binary, store, "--format", "vti", "--out", out, "--layers", "2..3",
        "--channel", "height,thickness",
    )
    grid = pv.read(out)
    nx, ny = meta["nx"], meta["ny"]
    assert tuple(grid.dimensions) == (nx, ny, 2)
    assert grid.spacing == pytest.approx((meta["spacing"], meta["spacing"], meta["dz"]))
    # Layer 2 is the first slice: z = (2 - 1) * dz.
    assert grid.origin == pytest.approx((*meta["origin"], meta["dz"]))
    assert list(grid.point_data.keys()) == ["height", "thickness"]
    k = 2 - meta["first"]
    for name in ["height", "thickness"]:
        got = np.asarray(grid.point_data[name]).reshape(2, ny, nx)
        assert_same_float(got, volume(root, name)[k : k + 2])


# ---------------------------------------------------------------------------------------
# NRRD


@pytest.mark.parametrize("name,extra", [("t.nrrd", []), ("t.nhdr", ["--gzip"])])
def test_nrrd_read_by_pynrrd(binary, store, root, meta, tmp_path, name, extra):
    import nrrd

    out = tmp_path / name
    export(binary, store, "--format", "nrrd", "--out", out, *extra)
    data, header = nrrd.read(str(out))
    nx, ny, nz = meta["nx"], meta["ny"], meta["nz"]
    assert header["type"] == "float"
    assert list(header["sizes"]) == [nx, ny, nz]
    assert header["encoding"] == ("gzip" if extra else "raw")
    assert header["space"] == "left-posterior-superior"
    s, dz = meta["spacing"], meta["dz"]
    np.testing.assert_allclose(header["space directions"], np.diag([s, s, dz]))
    z0 = (meta["first"] - 1) * dz
    np.testing.assert_allclose(header["space origin"], [*meta["origin"], z0])
    assert header["stereoct_channel"] == "thickness"
    assert data.shape == (nx, ny, nz)
    assert_same_float(np.ascontiguousarray(data.transpose(2, 1, 0)), volume(root, "thickness"))


def test_nrrd_u16_keeps_values_within_half_a_step(binary, store, root, tmp_path):
    import nrrd

    out = tmp_path / "d.nrrd"
    export(
        binary, store, "--format", "nrrd", "--out", out, "--channel", "densification",
        "--dtype", "u16", "--range-um", "-100,300",
    )
    data, header = nrrd.read(str(out))
    assert header["type"] in ("uint16", "unsigned short")
    assert header["stereoct_no_data"] == "0"
    assert header["stereoct_range_mm"] == "-0.1 0.3"
    stored = data.transpose(2, 1, 0)
    assert_within_half_step(stored, volume(root, "densification"), -0.1, 0.3, 65535)


# ---------------------------------------------------------------------------------------
# TIFF


def test_tiff_stack_read_by_tifffile(binary, store, root, meta, tmp_path):
    import tifffile

    out = tmp_path / "t.tif"
    export(binary, store, "--format", "tiff", "--out", out)
    with tifffile.TiffFile(out) as tif:
        assert tif.is_imagej
        ij = tif.imagej_metadata
        assert ij["images"] == meta["nz"] and ij["slices"] == meta["nz"]
        assert ij["unit"] == "mm"
        assert ij["spacing"] == pytest.approx(meta["dz"])
        assert len(tif.pages) == meta["nz"]
        page = tif.pages[0]
        n, d = page.tags["XResolution"].value
        assert n / d == pytest.approx(1 / meta["spacing"])
        assert page.tags["ResolutionUnit"].value == 1
        data = tif.asarray()
    assert data.shape == (meta["nz"], meta["ny"], meta["nx"])
    assert_same_float(data, volume(root, "thickness"))


def test_tiff_u8_has_an_imagej_calibration(binary, store, root, tmp_path):
    import tifffile

    out = tmp_path / "u.tif"
    export(
        binary, store, "--format", "tiff", "--out", out, "--channel", "unfused",
        "--dtype", "u8",
    )
    with tifffile.TiffFile(out) as tif:
        ij = tif.imagej_metadata
        data = tif.asarray()
    assert data.dtype == np.uint8
    lo, hi = span_mm(volume(root, "unfused"))
    step = (hi - lo) / 254
    assert ij["cf"] == 0 and ij["vunit"] == "mm"
    assert ij["c1"] == pytest.approx(step)
    assert ij["c0"] == pytest.approx(lo - step)
    assert_within_half_step(data, volume(root, "unfused"), lo, hi, 255)


# ---------------------------------------------------------------------------------------
# raw


def test_raw_sidecar_is_enough_to_read_it(binary, store, root, meta, tmp_path):
    out = tmp_path / "h.raw"
    export(binary, store, "--format", "raw", "--out", out, "--channel", "height")
    side = json.loads((tmp_path / "h.raw.json").read_text())
    assert side["dims"] == [meta["nx"], meta["ny"], meta["nz"]]
    assert side["byte_order"] == "little"
    assert side["order"].startswith("x fastest")
    assert side["no_data"] == "NaN"
    dtype = np.dtype(side["dtype"]).newbyteorder("<")
    data = np.fromfile(out, dtype=dtype).reshape(side["shape_zyx"])
    assert_same_float(data.astype(np.float32), volume(root, "height"))
    assert side["spacing_mm"] == pytest.approx([meta["spacing"], meta["spacing"], meta["dz"]])


# ---------------------------------------------------------------------------------------
# Drishti, checked the way its reader checks a .pvl.nc (independently of the Rust code)

PVL_TYPES = {"unsigned char": (0, 1, np.uint8), "unsigned short": (2, 2, np.uint16)}
UNITS = {"no units", "angstrom", "nanometer", "micron", "millimeter", "centimeter", "meter",
         "kilometer", "parsec", "kiloparsec"}


def drishti_load(pvl: Path):
    """What Drishti needs before it loads a volume: returns (fields, voxels z,y,x)."""
    lines = pvl.read_text().splitlines()
    # Drishti reads the second line and wants exactly the header's root element there.
    assert lines[0].strip() == "<!DOCTYPE Drishti_Header>"
    assert lines[1].strip() == "<PvlDotNcFileHeader>"
    assert lines[1] == "<PvlDotNcFileHeader>"
    doc = ET.parse(pvl).getroot()
    assert doc.tag == "PvlDotNcFileHeader"
    f = {child.tag: (child.text or "") for child in doc}
    for required in ["rawfile", "voxeltype", "pvlvoxeltype", "gridsize", "voxelunit",
                     "voxelsize", "description", "slabsize", "rawmap", "pvlmap"]:
        assert required in f, f"missing <{required}>"
    d, w, h = (int(v) for v in f["gridsize"].split())
    vx, vy, vz = (float(v) for v in f["voxelsize"].split())
    assert vx > 0 and vy > 0 and vz > 0
    assert f["voxelunit"] in UNITS
    code, bps, dtype = PVL_TYPES[f["pvlvoxeltype"]]
    slab = int(f["slabsize"])
    assert slab > 0
    rawmap = [float(v) for v in f["rawmap"].split()]
    pvlmap = [int(v) for v in f["pvlmap"].split()]
    assert len(rawmap) == len(pvlmap) >= 2
    nslabs = math.ceil(d / slab)
    slices = []
    for ns in range(nslabs):
        part = Path(f"{pvl}.{ns + 1:03d}")
        nslices = min(slab, d - ns * slab)
        assert part.stat().st_size == 13 + nslices * w * h * bps, part
        raw = part.read_bytes()
        assert raw[0] == code
        assert np.frombuffer(raw[1:13], "<i4").tolist() == [nslices, w, h]
        slices.append(np.frombuffer(raw[13:], dtype=np.dtype(dtype).newbyteorder("<")))
    data = np.concatenate(slices).reshape(d, w, h)
    return f, (d, w, h), (vx, vy, vz), rawmap, pvlmap, data


def test_drishti_default_u8_passes_the_reader_checks(binary, store, root, meta, tmp_path):
    out = tmp_path / "t.pvl.nc"
    export(binary, store, "--format", "drishti", "--out", out)
    f, dims, vsize, rawmap, pvlmap, data = drishti_load(out)
    assert dims == (meta["nz"], meta["ny"], meta["nx"])
    assert vsize == pytest.approx((meta["spacing"], meta["spacing"], meta["dz"]))
    assert f["voxelunit"] == "millimeter"
    assert f["voxeltype"] == "float" and f["pvlvoxeltype"] == "unsigned char"
    assert int(f["slabsize"]) >= meta["nz"], "one slab file"
    assert pvlmap == [1, 255]
    assert rawmap == pytest.approx(span_mm(volume(root, "thickness")))
    assert "0 = no data" in f["description"]
    assert_within_half_step(data, volume(root, "thickness"), rawmap[0], rawmap[-1], 255)


def test_drishti_volumes_share_one_grid(binary, store, root, meta, tmp_path):
    out = tmp_path / "v.pvl.nc"
    export(
        binary, store, "--format", "drishti", "--out", out, "--dtype", "u16",
        "--channel", "thickness", "--channel", "densification", "--channel", "geometry",
    )
    grids = []
    for ch in ["thickness", "densification"]:
        f, dims, _, rawmap, pvlmap, data = drishti_load(tmp_path / f"v-{ch}.pvl.nc")
        grids.append(dims)
        assert f["pvlvoxeltype"] == "unsigned short" and pvlmap == [1, 65535]
        # Drishti maps stored values back through rawmap/pvlmap piecewise linearly.
        want = volume(root, ch)
        ok = ~np.isnan(want)
        back = np.interp(data[ok].astype(np.float64), pvlmap, rawmap)
        step = (rawmap[-1] - rawmap[0]) / (pvlmap[-1] - pvlmap[0])
        assert np.abs(back - want[ok]).max() <= step / 2 + 1e-7
        assert (data[~ok] == 0).all()
    f, dims, _, rawmap, pvlmap, data = drishti_load(tmp_path / "v-geometry.pvl.nc")
    grids.append(dims)
    assert f["pvlvoxeltype"] == "unsigned char"
    np.testing.assert_array_equal(data, volume(root, "geometry"))
    assert len(set(grids)) == 1


def test_drishti_range_that_cuts_data_is_a_usage_error(binary, store, root, tmp_path):
    fused = volume(root, "fused")
    lo_um, hi_um = (round(float(q) * 1000) for q in np.nanpercentile(fused, [5, 95]))
    lo, hi = np.float32(lo_um / 1000.0), np.float32(hi_um / 1000.0)
    outside = int(np.sum((fused < lo) | (fused > hi)))
    assert outside > 0
    out = tmp_path / "f.pvl.nc"
    args = ["--format", "drishti", "--out", out, "--channel", "fused", f"--range-um={lo_um},{hi_um}"]
    p = export(binary, store, *args, ok=False)
    assert p.returncode == 2, p.stderr
    assert f"{outside} of" in p.stderr and "--clip" in p.stderr and "f.pvl.nc" in p.stderr
    assert list(tmp_path.iterdir()) == []
    export(binary, store, *args, "--clip")
    _, _, _, rawmap, _, data = drishti_load(out)
    assert rawmap == pytest.approx([lo_um / 1000.0, hi_um / 1000.0])
    assert (data[fused < lo] == 1).all() and (data[fused > hi] == 255).all()
    assert ((data[(fused >= lo) & (fused <= hi)] >= 1)).all()


def test_existing_output_needs_force(binary, store, tmp_path):
    out = tmp_path / "t.nrrd"
    out.write_bytes(b"keep")
    p = export(binary, store, "--format", "nrrd", "--out", out, ok=False)
    assert p.returncode == 1 and "t.nrrd" in p.stderr and "--force" in p.stderr
    assert out.read_bytes() == b"keep"
    export(binary, store, "--format", "nrrd", "--out", out, "--force")
    assert out.read_bytes().startswith(b"NRRD0004\n")


def test_usage_errors_exit_2(binary, store, tmp_path):
    out = tmp_path / "x.pvl.nc"
    for args, needle in [
        (["--channel", "nope"], "valid channels"),
        (["--layers", "3..1"], "empty layer range"),
        (["--layers", "1..99"], "not in the store"),
        (["--dtype", "f32"], "8- or 16-bit"),
        (["--gzip"], "--gzip"),
    ]:
        p = export(binary, store, "--format", "drishti", "--out", out, *args, ok=False)
        assert p.returncode == 2, (args, p.stderr)
        assert needle in p.stderr, (args, p.stderr)
    assert list(tmp_path.iterdir()) == []


def test_a_cropped_nrrd_is_the_stores_window_across_tile_edges(binary, store, root, meta, tmp_path):
    import nrrd

    out = tmp_path / "crop.nrrd"
    # x 55..70 mm is nodes 229..292 and y 20..40 mm nodes 83..167: across the tile edge at
    # node 256 in x, so two of the store's tiles a layer.
    export(binary, store, "--format", "nrrd", "--channel", "thickness", "--crop-mm", "55,70,20,40",
           "--out", out)
    s = meta["spacing"]
    i0, i1 = round((55 - meta["origin"][0]) / s), round((70 - meta["origin"][0]) / s)
    j0, j1 = round((20 - meta["origin"][1]) / s), round((40 - meta["origin"][1]) / s)
    assert i0 < 256 < i1
    data, header = nrrd.read(str(out), index_order="C")
    want = volume(root, "thickness")[:, j0:j1, i0:i1]
    assert data.shape == want.shape
    np.testing.assert_array_equal(data, want)
    origin = header["space origin"]
    assert origin[0] == pytest.approx(meta["origin"][0] + i0 * s)
    assert origin[1] == pytest.approx(meta["origin"][1] + j0 * s)
