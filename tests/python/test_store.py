"""Reads a stereoct build-volume store with zarr-python 3 and ome-zarr-py.

The store comes from `ingest/examples/write_sample_store.rs` with its default arguments;
its path is taken from the environment variable STEREOCT_TEST_STORE:

    cargo run -p stereoct-ingest --example write_sample_store -- /tmp/s.zarr
    STEREOCT_TEST_STORE=/tmp/s.zarr pytest tests/python/test_store.py

The expected values below restate the formulas documented in that example.
"""

import json
import os
from pathlib import Path

import numpy as np
import pytest
import zarr

NX, NY, NZ = 40, 30, 3
SPACING = 0.24
LAYER_SPACING = 0.06
ORIGIN_X, ORIGIN_Y = 1.0, 2.0
FLOAT_CHANNELS = [
    "unfused",
    "fused",
    "thickness",
    "densification",
    "fused_thickness",
    "height",
]
ALL_CHANNELS = FLOAT_CHANNELS + ["geometry"]


@pytest.fixture(scope="module")
def store_path() -> Path:
    path = os.environ.get("STEREOCT_TEST_STORE")
    if not path:
        pytest.fail("STEREOCT_TEST_STORE is not set (tests/run.sh sets it)")
    p = Path(path)
    assert (p / "zarr.json").is_file(), f"{p} has no zarr.json"
    return p


@pytest.fixture(scope="module")
def root(store_path):
    return zarr.open_group(store_path, mode="r")


def grids():
    z, y, x = np.meshgrid(
        np.arange(NZ, dtype=np.float64),
        np.arange(NY, dtype=np.float64),
        np.arange(NX, dtype=np.float64),
        indexing="ij",
    )
    return z, y, x


def expected(channel: str) -> np.ndarray:
    """The sample store's values, computed in float64 and rounded once to float32."""
    z, y, x = grids()
    hole = (x + y + z).astype(np.int64) % 17 == 0
    unfused = 0.001 * x - 0.002 * y + 0.01 * z
    thickness = 0.06 + 0.0001 * x
    densification = 0.1 + 0.001 * y
    if channel == "geometry":
        part = (x >= 10) & (x < 20 + z) & (y >= 5) & (y < 15)
        return np.where(part, 255, 0).astype(np.uint8)
    values = {
        "unfused": np.where(hole, np.nan, unfused),
        "fused": np.where(hole, np.nan, unfused - 0.05),
        "thickness": thickness,
        "densification": densification,
        "fused_thickness": thickness - densification,
        "height": np.where(z == 0, np.nan, 0.06 * (z + 1)),
    }[channel]
    return values.astype(np.float32)


def test_root_attributes(root):
    attrs = root.attrs["stereoct"]
    assert attrs["format_version"] == 6
    # 40 x 30 nodes is already at most 128 a side: level 0 only.
    assert attrs["levels"] == 1
    assert attrs["first_layer"] == 1
    assert attrs["layers"] == [1, 2, 3]
    assert attrs["layer_spacing_mm"] == pytest.approx(LAYER_SPACING)
    assert attrs["grid"]["nx"] == NX and attrs["grid"]["ny"] == NY
    assert attrs["grid"]["origin_mm"] == [ORIGIN_X, ORIGIN_Y]
    assert "layer_records" not in attrs
    records = root["records"]
    assert sorted(name for name, _ in records.groups()) == ["1", "2", "3"]
    stats = records["1"].attrs["stereoct"]["stats"]
    # Layer 1 height is all NaN: JSON carries null, not NaN.
    assert stats["height"]["mean"] is None
    assert stats["height"]["nan_fraction"] == 1.0
    assert stats["unfused"]["nan_fraction"] == pytest.approx(
        np.isnan(expected("unfused")[0]).mean()
    )


@pytest.mark.parametrize("channel", ALL_CHANNELS)
def test_zarr_python_reads_each_channel(root, channel):
    arr = root[f"{channel}/0"]
    assert isinstance(arr, zarr.Array)
    assert arr.shape == (NZ, NY, NX)
    want_dtype = np.uint8 if channel == "geometry" else np.float32
    assert arr.dtype == want_dtype
    assert arr.metadata.dimension_names == ("z", "y", "x")
    assert arr.chunks == (1, NY, NX)
    got = arr[:]
    want = expected(channel)
    if channel == "geometry":
        np.testing.assert_array_equal(got, want)
        assert arr.fill_value == 0
    else:
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
        # Exact: both sides round the same float64 value to float32 once.
        np.testing.assert_array_equal(got, want)
        assert np.isnan(arr.fill_value)


def test_values_at_known_indices(root):
    unfused = root["unfused/0"]
    # z=2, y=3, x=4: 0.004 - 0.006 + 0.02
    assert unfused[2, 3, 4] == np.float32(0.001 * 4 - 0.002 * 3 + 0.01 * 2)
    assert np.isnan(unfused[0, 0, 0])  # (0 + 0 + 0) % 17 == 0
    assert np.isnan(unfused[1, 6, 10])  # (10 + 6 + 1) % 17 == 0
    assert not np.isnan(unfused[1, 6, 11])
    assert np.isnan(root["height/0"][0, 12, 7])
    assert root["height/0"][2, 12, 7] == np.float32(0.18)
    geometry = root["geometry/0"]
    assert geometry[0, 5, 10] == 255 and geometry[0, 5, 20] == 0
    assert geometry[2, 14, 21] == 255 and geometry[2, 15, 21] == 0


def test_every_chunk_is_written_and_checksummed(store_path, root):
    # Chunks of fill values are written too, so an absent chunk always means a lost file.
    assert (store_path / "height/0/c/0/0/0").is_file()
    assert np.isnan(root["height/0"][0]).all()
    for channel in ALL_CHANNELS:
        meta = json.loads((store_path / channel / "0" / "zarr.json").read_text())
        # One shard per layer; its tiles and its index each end in a crc32c.
        (sharding,) = meta["codecs"]
        assert sharding["name"] == "sharding_indexed"
        config = sharding["configuration"]
        for codecs in (config["codecs"], config["index_codecs"]):
            assert codecs[-1]["name"] == "crc32c", codecs


def test_zarr_python_refuses_a_flipped_bit(store_path, tmp_path):
    import shutil

    copy = tmp_path / "copy.zarr"
    shutil.copytree(store_path, copy)
    chunk = copy / "unfused/0/c/1/0/0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x04
    chunk.write_bytes(bytes(data))
    arr = zarr.open_group(copy, mode="r")["unfused/0"]
    np.testing.assert_array_equal(arr[0], expected("unfused")[0])
    with pytest.raises(Exception):
        arr[1]


@pytest.mark.parametrize("channel", ALL_CHANNELS)
def test_ome_zarr_reads_each_channel(store_path, channel):
    from ome_zarr.io import parse_url
    from ome_zarr.reader import Multiscales, Reader

    location = parse_url(str(store_path / channel))
    assert location is not None
    nodes = list(Reader(location)())
    assert nodes, f"ome-zarr found no image at {store_path / channel}"
    image = nodes[0]
    assert image.load(Multiscales) is not None
    assert image.metadata["name"] == channel
    assert image.metadata["axes"] == [
        {"name": axis, "type": "space", "unit": "millimeter"} for axis in "zyx"
    ]
    (level0,) = image.metadata["coordinateTransformations"]
    assert level0[0]["type"] == "scale"
    assert level0[0]["scale"] == pytest.approx([LAYER_SPACING, SPACING, SPACING])
    assert level0[1]["type"] == "translation"
    assert level0[1]["translation"] == pytest.approx([0.0, ORIGIN_Y, ORIGIN_X])
    assert len(image.data) == 1
    data = np.asarray(image.data[0])
    assert data.shape == (NZ, NY, NX)
    np.testing.assert_array_equal(data, expected(channel))


def test_ngff_metadata_validates(store_path):
    """The channel groups pass the NGFF 0.5 models that ome-zarr-py depends on."""
    v05 = pytest.importorskip("ome_zarr_models.v05")
    for channel in ALL_CHANNELS:
        image = v05.Image.from_zarr(zarr.open_group(store_path / channel, mode="r"))
        (ms,) = image.attributes.ome.multiscales
        assert [a.name for a in ms.axes] == ["z", "y", "x"]


def test_metadata_is_plain_json(store_path):
    # No NaN/Infinity tokens: strict JSON parsers (browsers, Neuroglancer) must read it.
    for meta in store_path.rglob("zarr.json"):
        text = meta.read_text()
        if meta.parent.name == "0":
            text = text.replace('"NaN"', '""')  # the fill value is a JSON string
        json.loads(text, parse_constant=lambda c: pytest.fail(f"{meta}: {c}"))
