//! Tiles: the unit of a region read.
//!
//! From format 6 each layer of an array is one shard (Zarr's `sharding_indexed`) of
//! [`TILE_EDGE`]-node tiles, so a layer is still one file to append and map, and a region
//! (a render's crop, a brick) decodes only the tiles it touches. A layer's record keeps a
//! crc32c per tile of every channel at every level ([`TileSums`]), so a region read is
//! checked against the record as a whole-layer read is, without reading the whole layer.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use zarrs::array::ArraySubset;

use super::{
    Channel, LayerRecord, Slice, Store, StoreError, Values, crc_f32, crc_u8, lock, zarr_err,
};
use crate::surface::grid::{Grid, Map2, Mask2};

/// The tile edge in nodes: 256 x 256 float32 is 256 KiB, a few per layer of the full
/// platform (1410 x 938 is 6 x 4 tiles) and one or four for small grids.
pub const TILE_EDGE: usize = 256;

/// The crc32c of every tile of a layer, per level and channel.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TileSums {
    /// The tile edge in nodes, at every level.
    pub edge: usize,
    /// Level -> channel -> one crc32c (8 hex digits) per tile of that level's grid, tile
    /// rows in y order, tiles in a row in x order; each over the tile's values row-major
    /// (little-endian), clipped at the grid's edge.
    pub levels: BTreeMap<u32, BTreeMap<Channel, Vec<String>>>,
}

impl TileSums {
    /// The tile edge (at least 1, whatever a damaged record says) and the sums of
    /// `channel` at `level`.
    fn at(&self, level: usize, channel: Channel) -> Option<(usize, &[String])> {
        let sums = self.levels.get(&(level as u32))?.get(&channel)?;
        Some((self.edge.max(1), sums.as_slice()))
    }
}

/// The tile sums a record holds for `channel` at `level`: none before format 6.
fn tiled(rec: &LayerRecord, level: usize, channel: Channel) -> Option<(usize, &[String])> {
    rec.tiles.as_ref()?.at(level, channel)
}

/// A rectangle of nodes of a level's grid: x in `i0..i1`, y in `j0..j1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NodeRect {
    pub i0: usize,
    pub i1: usize,
    pub j0: usize,
    pub j1: usize,
}

impl NodeRect {
    pub fn whole(grid: &Grid) -> NodeRect {
        NodeRect {
            i0: 0,
            i1: grid.nx,
            j0: 0,
            j1: grid.ny,
        }
    }

    pub fn width(&self) -> usize {
        self.i1.saturating_sub(self.i0)
    }

    pub fn height(&self) -> usize {
        self.j1.saturating_sub(self.j0)
    }

    /// The rectangle inside `grid`.
    fn clipped(&self, grid: &Grid) -> NodeRect {
        let i1 = self.i1.min(grid.nx);
        let j1 = self.j1.min(grid.ny);
        NodeRect {
            i0: self.i0.min(i1),
            i1,
            j0: self.j0.min(j1),
            j1,
        }
    }

    /// The tiles it touches, as a rectangle of tile indices.
    fn tiles(&self, edge: usize) -> NodeRect {
        NodeRect {
            i0: self.i0 / edge,
            i1: self.i1.div_ceil(edge),
            j0: self.j0 / edge,
            j1: self.j1.div_ceil(edge),
        }
    }

    /// Grown outward to whole tiles, clipped to the grid.
    fn aligned(&self, edge: usize, grid: &Grid) -> NodeRect {
        let t = self.tiles(edge);
        NodeRect {
            i0: t.i0 * edge,
            i1: (t.i1 * edge).min(grid.nx),
            j0: t.j0 * edge,
            j1: (t.j1 * edge).min(grid.ny),
        }
    }

    /// Copies this rectangle out of `values`, which hold `within` row-major.
    fn copy_from<T: Copy>(&self, values: &[T], within: &NodeRect) -> Vec<T> {
        let w = within.width();
        let mut out = Vec::with_capacity(self.width() * self.height());
        for j in self.j0..self.j1 {
            let row = (j - within.j0) * w;
            out.extend_from_slice(&values[row + self.i0 - within.i0..row + self.i1 - within.i0]);
        }
        out
    }
}

/// The crc32c of each tile of `r` (tile-aligned), whose values `values` holds row-major;
/// with the tile's index in the grid's tile order.
fn rect_tile_sums(
    values: Values<'_>,
    r: &NodeRect,
    edge: usize,
    grid: &Grid,
) -> Vec<(usize, String)> {
    let tiles_x = grid.nx.div_ceil(edge);
    let t = r.tiles(edge);
    let mut out = Vec::with_capacity(t.width() * t.height());
    for tj in t.j0..t.j1 {
        for ti in t.i0..t.i1 {
            let tile = NodeRect {
                i0: ti * edge,
                i1: ((ti + 1) * edge).min(grid.nx),
                j0: tj * edge,
                j1: ((tj + 1) * edge).min(grid.ny),
            };
            let crc = match values {
                Values::F32(v) => crc_f32(&tile.copy_from(v, r)),
                Values::U8(v) => crc_u8(&tile.copy_from(v, r)),
            };
            out.push((tj * tiles_x + ti, crc));
        }
    }
    out
}

/// The crc32c of every tile of a whole layer slice on `grid`, in the grid's tile order.
pub(super) fn tile_sums(values: Values<'_>, grid: &Grid, edge: usize) -> Vec<String> {
    rect_tile_sums(values, &NodeRect::whole(grid), edge, grid)
        .into_iter()
        .map(|(_, crc)| crc)
        .collect()
}

/// A tile whose values disagree with the record, or a reason the tiles could not be read.
pub(super) fn first_bad_tile(
    values: Values<'_>,
    r: &NodeRect,
    edge: usize,
    grid: &Grid,
    want: &[String],
) -> Option<String> {
    rect_tile_sums(values, r, edge, grid)
        .into_iter()
        .find_map(|(k, got)| match want.get(k) {
            Some(w) if *w == got => None,
            Some(w) => Some(format!("tile {k}: crc32c {got}, recorded {w}")),
            None => Some(format!("tile {k}: not in the record")),
        })
}

/// What one read of a layer found against its record.
pub(super) enum Check<T> {
    Agrees(T),
    Disagrees { channel: Channel, detail: String },
}

impl Store {
    /// [`Store::read_map_level`] restricted to the nodes `rect` of the level's grid (clipped
    /// to it): a map of `rect`'s size. Only the tiles `rect` touches are decoded, checked
    /// against the record's tile sums; a layer whose record has none (written before
    /// format 6) is read whole and checked as [`Store::read_map_level`] does.
    pub fn read_map_region(
        &self,
        channel: Channel,
        layer: u32,
        level: usize,
        rect: NodeRect,
    ) -> Result<Map2, StoreError> {
        let (r, slice) = self.read_region(channel, layer, level, rect)?;
        let data = match slice {
            Slice::F32(v) => v,
            Slice::U8(v) => v.into_iter().map(f32::from).collect(),
        };
        Ok(Map2 {
            nx: r.width(),
            ny: r.height(),
            data,
        })
    }

    /// [`Store::read_geometry_level`] restricted to `rect`, as [`Store::read_map_region`].
    pub fn read_geometry_region(
        &self,
        layer: u32,
        level: usize,
        rect: NodeRect,
    ) -> Result<Mask2, StoreError> {
        let (r, slice) = self.read_region(Channel::Geometry, layer, level, rect)?;
        let data = match slice {
            Slice::U8(v) => v,
            Slice::F32(v) => v.into_iter().map(|x| x as u8).collect(),
        };
        Ok(Mask2 {
            nx: r.width(),
            ny: r.height(),
            data,
        })
    }

    /// A stamp of tile `t` (column, row) of `channel` at `level` of `layer` that changes
    /// whenever the layer is rewritten: the tile's crc32c from the record, or the layer's
    /// checksum of the channel where the record has no tile sums; None for a record with
    /// neither (a cache has nothing to key on).
    pub fn tile_stamp(
        &self,
        layer: u32,
        level: usize,
        channel: Channel,
        t: (usize, usize),
    ) -> Option<String> {
        let rec = self.records.get(&layer)?;
        let grid = self.level_grid(level)?;
        let per_tile = tiled(rec, level, channel)
            .and_then(|(edge, sums)| sums.get(t.1 * grid.nx.div_ceil(edge) + t.0));
        match per_tile {
            Some(s) => Some(s.clone()),
            None => Some(format!(
                "{level}:{}",
                rec.checksums.as_ref()?.get(&channel)?
            )),
        }
    }

    fn read_region(
        &self,
        channel: Channel,
        layer: u32,
        level: usize,
        rect: NodeRect,
    ) -> Result<(NodeRect, Slice), StoreError> {
        let grid = self.checked_level_grid(level)?;
        let r = rect.clipped(&grid);
        let z = self.listed_z(layer)?;
        let whole = r == NodeRect::whole(&grid);
        let has_tiles = self
            .records
            .get(&layer)
            .and_then(|rec| tiled(rec, level, channel))
            .is_some();
        if whole || !has_tiles {
            let slice = self
                .read_checked(layer, level, &[channel])?
                .pop()
                .unwrap_or(Slice::F32(Vec::new()));
            if whole {
                return Ok((r, slice));
            }
            let all = NodeRect::whole(&grid);
            return Ok((r, slice.crop(&r, &all)));
        }
        let slice = self.consistent_read(layer, level, |rec| {
            let Some((edge, want)) = rec.and_then(|rec| tiled(rec, level, channel)) else {
                // Rewritten since by a writer without tile sums: read it whole.
                let s = self.read_slice(channel, level, layer, z)?;
                return Ok(self.check_whole(rec, level, channel, s));
            };
            let a = r.aligned(edge, &grid);
            let s = match self.read_aligned(channel, level, layer, z, &a) {
                Ok(s) => s,
                // A tile index and tiles from two versions of a shard being replaced
                // do not decode: read again once the writer is done.
                Err(e) if lock::live_writer(&self.path).is_some() => {
                    return Ok(Check::Disagrees {
                        channel,
                        detail: e.to_string(),
                    });
                }
                Err(e) => return Err(e),
            };
            Ok(match first_bad_tile(s.values(), &a, edge, &grid, want) {
                None => Check::Agrees(s.crop(&r, &a)),
                Some(detail) => Check::Disagrees { channel, detail },
            })
        })?;
        Ok((r, slice))
    }

    /// The tile-aligned rectangle `a` of one layer, through zarrs' partial reads of its
    /// shard; a shard that is not there is an error, never fill.
    fn read_aligned(
        &self,
        channel: Channel,
        level: usize,
        layer: u32,
        z: u64,
        a: &NodeRect,
    ) -> Result<Slice, StoreError> {
        let array = &self.arrays[channel.index()][level];
        let shard = array
            .chunk_shape_usize(&[z, 0, 0])
            .map_err(|e| zarr_err(&self.path, e.to_string()))?;
        let (sy, sx) = (shard[1].max(1), shard[2].max(1));
        for cj in a.j0 / sy..a.j1.div_ceil(sy) {
            for ci in a.i0 / sx..a.i1.div_ceil(sx) {
                let key = array.chunk_key(&[z, cj as u64, ci as u64]);
                if !self.storage.exists(key.as_str())? {
                    return Err(StoreError::MissingChunk {
                        path: self.path.clone(),
                        layer,
                        channel,
                        file: self.storage.describe(key.as_str()),
                    });
                }
            }
        }
        let subset = ArraySubset::new_with_ranges(&[
            z..z + 1,
            a.j0 as u64..a.j1 as u64,
            a.i0 as u64..a.i1 as u64,
        ]);
        let damaged = |e: zarrs::array::ArrayError| StoreError::DamagedChunk {
            path: self.path.clone(),
            layer,
            channel,
            file: self.storage.describe(
                array
                    .chunk_key(&[z, (a.j0 / sy) as u64, (a.i0 / sx) as u64])
                    .as_str(),
            ),
            message: e.to_string(),
        };
        Ok(if channel == Channel::Geometry {
            Slice::U8(
                array
                    .retrieve_array_subset::<Vec<u8>>(&subset)
                    .map_err(damaged)?,
            )
        } else {
            Slice::F32(
                array
                    .retrieve_array_subset::<Vec<f32>>(&subset)
                    .map_err(damaged)?,
            )
        })
    }
}

/// `s` (one channel of a layer at `level`, read whole) against the record's tile sums: the
/// error for the first tile that disagrees (a record whose tile sums are wrong would fail
/// every region read of that tile).
pub(super) fn check_tiles(
    store: &Store,
    layer: u32,
    level: usize,
    channel: Channel,
    s: &Slice,
) -> Option<StoreError> {
    let record = store.record(layer)?;
    record.tiles.as_ref()?;
    let grid = store.level_grid(level)?;
    // A record with tile sums but none for this channel and level disagrees with every tile.
    let (edge, want) = tiled(record, level, channel).unwrap_or((TILE_EDGE, &[]));
    let detail = first_bad_tile(s.values(), &NodeRect::whole(&grid), edge, &grid, want)?;
    Some(StoreError::ChecksumMismatch {
        path: store.path().to_path_buf(),
        layer,
        channel,
        detail: format!("level {level}, tile sums: {detail} (re-ingesting the layer repairs it)"),
    })
}

impl Slice {
    /// The rectangle `r` of a slice holding `within`.
    fn crop(&self, r: &NodeRect, within: &NodeRect) -> Slice {
        match self {
            Slice::F32(v) => Slice::F32(r.copy_from(v, within)),
            Slice::U8(v) => Slice::U8(r.copy_from(v, within)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(nx: usize, ny: usize) -> Grid {
        Grid {
            nx,
            ny,
            spacing_mm: 1.0,
            origin_mm: [0.0, 0.0],
        }
    }

    #[test]
    fn tiles_cover_the_grid_in_row_order_and_clip_at_its_edge() {
        let g = grid(5, 3);
        let v: Vec<u8> = (0..15).collect();
        let sums = tile_sums(Values::U8(&v), &g, 2);
        // 3 tiles across (2, 2, 1 wide), 2 down (2, 1 high).
        assert_eq!(sums.len(), 6);
        assert_eq!(sums[0], crc_u8(&[0u8, 1, 5, 6]));
        assert_eq!(sums[2], crc_u8(&[4u8, 9]));
        assert_eq!(sums[3], crc_u8(&[10u8, 11]));
        assert_eq!(sums[5], crc_u8(&[14u8]));
        // One tile over the whole grid is the whole-layer checksum.
        assert_eq!(tile_sums(Values::U8(&v), &g, 8), vec![crc_u8(&v)]);
    }

    #[test]
    fn a_region_grows_to_whole_tiles_inside_the_grid() {
        let g = grid(300, 270);
        let r = NodeRect {
            i0: 255,
            i1: 257,
            j0: 0,
            j1: 1,
        };
        let a = r.aligned(256, &g);
        assert_eq!((a.i0, a.i1, a.j0, a.j1), (0, 300, 0, 256));
        let edge = NodeRect {
            i0: 256,
            i1: 300,
            j0: 256,
            j1: 270,
        };
        assert_eq!(edge.aligned(256, &g), edge);
        assert_eq!(
            edge.tiles(256),
            NodeRect {
                i0: 1,
                i1: 2,
                j0: 1,
                j1: 2
            }
        );
    }

    #[test]
    fn a_bad_tile_is_named_and_agreeing_tiles_pass() {
        let g = grid(4, 4);
        let v: Vec<f32> = (0..16).map(|k| k as f32).collect();
        let want = tile_sums(Values::F32(&v), &g, 2);
        let r = NodeRect::whole(&g);
        assert_eq!(first_bad_tile(Values::F32(&v), &r, 2, &g, &want), None);
        let mut bad = v.clone();
        bad[2 * 4 + 3] = -1.0; // tile 3: x 2..4, y 2..4
        let found = first_bad_tile(Values::F32(&bad), &r, 2, &g, &want).expect("a bad tile");
        assert!(found.starts_with("tile 3:"), "{found}");
        // A region of the lower-right tile alone is checked against its own entry.
        let r3 = NodeRect {
            i0: 2,
            i1: 4,
            j0: 2,
            j1: 4,
        };
        let part = r3.copy_from(&v, &r);
        assert_eq!(first_bad_tile(Values::F32(&part), &r3, 2, &g, &want), None);
        let part_bad = r3.copy_from(&bad, &r);
        assert!(first_bad_tile(Values::F32(&part_bad), &r3, 2, &g, &want).is_some());
    }
}
