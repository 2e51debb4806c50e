"""The resolution levels of a store written by `stereoct ingest`, read as a pyramid by
ome-zarr-py's Reader (what napari-ome-zarr hands to napari) and by zarr-python.

tests/run.sh writes the store (3 layers of the 425 x 316 synthetic build) and sets
STEREOCT_TEST_BUILD_STORE. Level l halves x and y l times: each node is the mean of the
finite level-0 values of its 2^l x 2^l block (cut by the grid's edge), geometry goes by
majority (a tie is part), z is never halved; levels stop at the first one at most 128
nodes a side: 425 x 316, 213 x 158, 107 x 79.
"""

import os
from pathlib import Path

import numpy as np
import pytest
import zarr

NX, NY, NZ = 425, 316, 3
SPACING = 0.24
LAYER_SPACING = 0.06
SHAPES = [(NZ, 316, 425), (NZ, 158, 213), (NZ, 79, 107)]
FLOAT_CHANNELS = ["unfused", "fused", "thickness", "densification", "fused_thickness", "height"]


@pytest.fixture(scope="module")
def store() -> Path:
    value = os.environ.get("STEREOCT_TEST_BUILD_STORE")
    if not value:
        pytest.fail("STEREOCT_TEST_BUILD_STORE is not set (tests/run.sh sets it)")
    return Path(value)


def blocks(level0: np.ndarray, level: int):
    """The (nz, ny_l, b, nx_l, b) view of level 0 padded to whole blocks, and which of its
    entries are real nodes (not padding)."""
    b = 2**level
    nz, ny, nx = level0.shape
    py, px = -ny % b, -nx % b
    fill = 0 if level0.dtype == np.uint8 else np.nan
    padded = np.pad(level0, ((0, 0), (0, py), (0, px)), constant_values=fill)
    real = np.pad(np.ones(level0.shape, bool), ((0, 0), (0, py), (0, px)))
    shape = (nz, padded.shape[1] // b, b, padded.shape[2] // b, b)
    return padded.reshape(shape), real.reshape(shape)


def block_means(level0: np.ndarray, level: int) -> np.ndarray:
    v, _ = blocks(level0.astype(np.float64), level)
    finite = np.isfinite(v)
    count = finite.sum(axis=(2, 4))
    total = np.where(finite, v, 0.0).sum(axis=(2, 4))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan).astype(np.float32)


def block_majority(level0: np.ndarray, level: int) -> np.ndarray:
    v, real = blocks(level0, level)
    part = ((v != 0) & real).sum(axis=(2, 4))
    nodes = real.sum(axis=(2, 4))
    return np.where(2 * part >= nodes, v.max(axis=(2, 4)), 0).astype(np.uint8)


def read_image(store: Path, channel: str):
    from ome_zarr.io import parse_url
    from ome_zarr.reader import Multiscales, Reader

    nodes = list(Reader(parse_url(str(store / channel)))())
    assert nodes, f"ome-zarr found no image at {store / channel}"
    assert nodes[0].load(Multiscales) is not None
    return nodes[0]


@pytest.mark.parametrize("channel", FLOAT_CHANNELS + ["geometry"])
def test_ome_zarr_reads_the_pyramid(store, channel):
    image = read_image(store, channel)
    assert [tuple(d.shape) for d in image.data] == SHAPES
    transforms = image.metadata["coordinateTransformations"]
    assert len(transforms) == len(SHAPES)
    root = zarr.open_group(store, mode="r")
    x0, y0 = root.attrs["stereoct"]["grid"]["origin_mm"]
    for level, (scale, translation) in enumerate(transforms):
        f = 2**level
        assert scale["type"] == "scale"
        assert scale["scale"] == pytest.approx([LAYER_SPACING, SPACING * f, SPACING * f])
        # A coarse node sits at the centre of the level-0 nodes it covers.
        shift = (f - 1) / 2 * SPACING
        assert translation["translation"] == pytest.approx([0.0, y0 + shift, x0 + shift])
    level0 = np.asarray(image.data[0])
    for level in range(1, len(SHAPES)):
        got = np.asarray(image.data[level])
        if channel == "geometry":
            np.testing.assert_array_equal(got, block_majority(level0, level))
        else:
            want = block_means(level0, level)
            np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
            # The store sums in a different order: equal to float32 rounding.
            np.testing.assert_allclose(got, want, rtol=2e-7, atol=0, equal_nan=True)


def test_levels_are_means_not_samples(store):
    """A strided sample or a mean of level-1 means would not pass: level 2 differs from
    both where the surface varies."""
    root = zarr.open_group(store, mode="r")
    level0 = root["unfused/0"][:]
    level2 = root["unfused/2"][:]
    sampled = level0[:, ::4, ::4]
    assert np.nanmax(np.abs(level2 - sampled)) > 1e-4
    mean_of_means = block_means(block_means(level0, 1), 1)
    want = block_means(level0, 2)
    np.testing.assert_allclose(level2, want, rtol=2e-7, equal_nan=True)
    differs = np.isfinite(want) & (np.abs(mean_of_means - want) > 1e-6)
    # Blocks cut by a hole or the edge weigh their nodes, not their sub-blocks.
    assert differs.any()


def test_ngff_models_validate_the_pyramid(store):
    v05 = pytest.importorskip("ome_zarr_models.v05")
    for channel in FLOAT_CHANNELS + ["geometry"]:
        image = v05.Image.from_zarr(zarr.open_group(store / channel, mode="r"))
        (ms,) = image.attributes.ome.multiscales
        assert [d.path for d in ms.datasets] == ["0", "1", "2"]


def test_levels_in_the_root_and_the_records(store):
    root = zarr.open_group(store, mode="r")
    attrs = root.attrs["stereoct"]
    assert attrs["format_version"] == 6
    assert attrs["levels"] == len(SHAPES)
    import google_crc32c

    for layer in attrs["layers"]:
        record = root["records"][str(layer)].attrs["stereoct"]
        sums = record["level_checksums"]
        assert sorted(sums) == ["1", "2"]
        for level in ("1", "2"):
            for channel in FLOAT_CHANNELS + ["geometry"]:
                values = np.ascontiguousarray(root[f"{channel}/{level}"][layer - 1])
                crc = f"{google_crc32c.value(values.astype('<' + values.dtype.str[1:]).tobytes()):08x}"
                assert sums[level][channel] == crc, (layer, level, channel)
