//! The volume a render marches through: one channel of the store (or a volume built in
//! memory), quantised linearly to 16 bits with the mapping kept, plus the geometry mask.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};

use rayon::prelude::*;
use stereoct_ingest::store::{Channel, NodeRect, Store, StoreError};

/// Stored integer reserved for "no data" (NaN): fully transparent in every transfer function.
pub const NO_DATA: u16 = 0;

/// A linear quantisation of mm values: `lo_mm -> 1`, `hi_mm -> 65535`; NaN -> [`NO_DATA`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Quantizer {
    pub lo_mm: f64,
    pub hi_mm: f64,
}

impl Quantizer {
    /// The mapping of chapter 4: [-0.200, 0.200] mm.
    pub const HEIGHTS: Quantizer = Quantizer {
        lo_mm: -0.200,
        hi_mm: 0.200,
    };

    /// mm per quantisation step.
    pub fn step_mm(&self) -> f64 {
        (self.hi_mm - self.lo_mm) / 65534.0
    }

    pub fn quantize(&self, v: f32) -> u16 {
        if v.is_nan() {
            return NO_DATA;
        }
        let t = (v as f64 - self.lo_mm) / (self.hi_mm - self.lo_mm);
        // floor(x + 1.5) is 1 + round(x) for x >= 0 and, unlike `round`, inlines: this
        // runs once per voxel of every render.
        (t.clamp(0.0, 1.0) * 65534.0 + 1.5) as u16
    }

    /// The mm value a stored integer stands for (NaN for [`NO_DATA`]).
    pub fn value_mm(&self, q: u16) -> f64 {
        if q == NO_DATA {
            return f64::NAN;
        }
        self.lo_mm + (q as f64 - 1.0) * self.step_mm()
    }
}

/// A channel volume on its grid. World coordinates are mm: voxel (i, j, k) spans
/// `box_min + [i, j, k] * voxel_mm` to one voxel further, z up through the layers.
#[derive(Debug, Clone, PartialEq)]
pub struct Volume {
    pub dims: [usize; 3],
    /// Voxel size in mm (x, y, z = layer spacing).
    pub voxel_mm: [f64; 3],
    /// World position of the lower corner of voxel (0, 0, 0), mm.
    pub box_min_mm: [f64; 3],
    /// Values in mm, x fastest then y then z; NaN = no data.
    pub values: Vec<f32>,
    /// Part mask (non-zero = part), same layout; empty when not loaded.
    pub geometry: Vec<u8>,
    /// Layer number of z index 0.
    pub first_layer: u32,
    pub channel: String,
    /// The store's resolution level it was read at (0 = full resolution).
    pub level: usize,
}

/// What a frame says of the volume it shows (box, voxels, titles): the same for a volume
/// read whole and for one paged at mixed levels.
#[derive(Debug, Clone, PartialEq)]
pub struct Extent {
    pub dims: [usize; 3],
    /// Voxel size in mm of the finest level shown.
    pub voxel_mm: [f64; 3],
    pub box_min_mm: [f64; 3],
    pub first_layer: u32,
    pub channel: String,
    /// The finest and the coarsest level of the store shown.
    pub levels: [usize; 2],
}

impl Volume {
    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn extent(&self) -> Extent {
        Extent {
            dims: self.dims,
            voxel_mm: self.voxel_mm,
            box_min_mm: self.box_min_mm,
            first_layer: self.first_layer,
            channel: self.channel.clone(),
            levels: [self.level; 2],
        }
    }

    /// Whether the part mask was read with the values.
    pub fn has_geometry(&self) -> bool {
        !self.is_empty() && self.geometry.len() == self.len()
    }

    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (k * self.dims[1] + j) * self.dims[0] + i
    }

    /// Finite min and max in mm (None when all NaN).
    pub fn finite_range(&self) -> Option<(f32, f32)> {
        finite_range(&self.values)
    }

    /// Loads `channel` for `layers` (inclusive) from the store at resolution `level`,
    /// optionally cropped to `crop_mm = [x0, x1, y0, y1]`, with the geometry mask when
    /// `with_geometry`.
    pub fn from_store(
        store: &Store,
        channel: Channel,
        layers: (u32, u32),
        crop_mm: Option<[f64; 4]>,
        with_geometry: bool,
        level: usize,
    ) -> Result<Volume, StoreError> {
        let h = store.header();
        let g = store
            .level_grid(level)
            .ok_or_else(|| StoreError::NoSuchLevel {
                path: store.path().to_path_buf(),
                level,
                count: store.level_count(),
            })?;
        let [i0, i1, j0, j1] = crop_nodes(&g, crop_mm);
        let rect = NodeRect { i0, i1, j0, j1 };
        let (nx, ny) = (rect.width(), rect.height());
        let nz = (layers.1 - layers.0 + 1) as usize;
        let plane = nx * ny;
        let mut values = vec![f32::NAN; plane * nz];
        let mut geometry = vec![0u8; if with_geometry { plane * nz } else { 0 }];
        if plane > 0 {
            // Layers decode in parallel, each into its own z slab; the first failing layer
            // (lowest number) is the error, whatever the threads' timing.
            let mut geo_slabs: Vec<Option<&mut [u8]>> = if with_geometry {
                geometry.chunks_mut(plane).map(Some).collect()
            } else {
                (0..nz).map(|_| None).collect()
            };
            let results: Vec<Result<(), StoreError>> = values
                .par_chunks_mut(plane)
                .zip(geo_slabs.par_iter_mut())
                .enumerate()
                .map(|(k, (slab, geo))| {
                    // A crop decodes only the store's tiles it touches.
                    let layer = layers.0 + k as u32;
                    slab.copy_from_slice(&store.read_map_region(channel, layer, level, rect)?.data);
                    if let Some(geo) = geo {
                        geo.copy_from_slice(&store.read_geometry_region(layer, level, rect)?.data);
                    }
                    Ok(())
                })
                .collect();
            results.into_iter().collect::<Result<(), StoreError>>()?;
        }
        let dz = h.layer_spacing_mm;
        Ok(Volume {
            dims: [nx, ny, nz],
            voxel_mm: [g.spacing_mm, g.spacing_mm, dz],
            box_min_mm: [
                g.origin_mm[0] + (i0 as f64 - 0.5) * g.spacing_mm,
                g.origin_mm[1] + (j0 as f64 - 0.5) * g.spacing_mm,
                (layers.0 - h.first_layer) as f64 * dz,
            ],
            values,
            geometry,
            first_layer: layers.0,
            channel: channel.name().to_string(),
            level,
        })
    }
}

/// The node ranges `[i0, i1, j0, j1]` (ends exclusive) of `grid` inside `crop_mm`
/// (`[x0, x1, y0, y1]`), the whole grid without one.
/// Why a crop holds no node of `grid`: the message names the grid's extent.
pub fn empty_crop(grid: &stereoct_ingest::Grid, [x0, x1, y0, y1]: [f64; 4]) -> String {
    let end = |o: f64, n: usize| o + n as f64 * grid.spacing_mm;
    format!(
        "--crop-mm x {x0}..{x1}, y {y0}..{y1} mm holds no grid node: the grid spans x \
         {:.2}..{:.2} mm, y {:.2}..{:.2} mm",
        grid.origin_mm[0],
        end(grid.origin_mm[0], grid.nx),
        grid.origin_mm[1],
        end(grid.origin_mm[1], grid.ny),
    )
}

pub fn crop_nodes(grid: &stereoct_ingest::Grid, crop_mm: Option<[f64; 4]>) -> [usize; 4] {
    let g = grid;
    match crop_mm {
        Some([x0, x1, y0, y1]) => {
            let idx = |v: f64, o: f64, n: usize| {
                (((v - o) / g.spacing_mm).round().max(0.0) as usize).min(n)
            };
            [
                idx(x0, g.origin_mm[0], g.nx),
                idx(x1, g.origin_mm[0], g.nx),
                idx(y0, g.origin_mm[1], g.ny),
                idx(y1, g.origin_mm[1], g.ny),
            ]
        }
        None => [0, g.nx, 0, g.ny],
    }
}

/// Whole-store channel volumes kept between renders (what `watch` keeps between layers, and
/// what the presets of one report share): a channel is read once, and when the store has
/// grown by layers on top, only those are read. Each kept layer carries the checksums its
/// record had when read, so a layer rewritten since (a re-ingest, or the layers above it
/// recomputed) is noticed and the volume read again; stores whose records have no checksums
/// (format 1 and 2) are not kept. At most `budget_bytes` are kept; a volume beyond that is
/// read for each render, as without a cache.
pub struct VolumeCache {
    budget_bytes: usize,
    kept: Vec<Kept>,
}

struct Kept {
    volume: Volume,
    /// The record checksums of each layer of the volume, from its first layer up.
    stamps: Vec<BTreeMap<Channel, String>>,
}

impl Kept {
    fn bytes(&self) -> usize {
        self.volume.values.len() * 4 + self.volume.geometry.len()
    }
}

impl VolumeCache {
    /// What a report or a watch keeps by default: 3 GiB, the sample's channels several
    /// hundred layers deep.
    pub const DEFAULT_BUDGET: usize = 3 << 30;

    pub fn new(budget_bytes: usize) -> VolumeCache {
        VolumeCache {
            budget_bytes,
            kept: Vec::new(),
        }
    }

    /// The volume of `channel` over all of the store's layers `layers` (contiguous), with
    /// the geometry mask when `with_geometry` (a kept volume may carry it anyway: renders
    /// that do not overlay it ignore it); `None` when it is not kept (over budget, or a
    /// store without record checksums): read it then with [`Volume::from_store`].
    pub fn get(
        &mut self,
        store: &Store,
        channel: Channel,
        layers: (u32, u32),
        with_geometry: bool,
    ) -> Result<Option<&Volume>, StoreError> {
        let Some(stamps) = (layers.0..=layers.1)
            .map(|l| store.record(l).and_then(|r| r.checksums.clone()))
            .collect::<Option<Vec<_>>>()
        else {
            return Ok(None);
        };
        let name = channel.name();
        let at = self.kept.iter().position(|k| {
            k.volume.channel == name
                && k.volume.first_layer == layers.0
                && (!with_geometry || k.volume.has_geometry())
                && k.stamps.len() <= stamps.len()
                && k.stamps[..] == stamps[..k.stamps.len()]
        });
        let mut kept = match at {
            Some(i) => self.kept.swap_remove(i),
            None => {
                self.kept.retain(|k| k.volume.channel != name);
                let volume = Volume::from_store(store, channel, layers, None, with_geometry, 0)?;
                Kept {
                    volume,
                    stamps: stamps.clone(),
                }
            }
        };
        let have = kept.stamps.len() as u32;
        if layers.0 + have <= layers.1 {
            let geo = kept.volume.has_geometry();
            let above =
                Volume::from_store(store, channel, (layers.0 + have, layers.1), None, geo, 0)?;
            kept.volume.values.extend_from_slice(&above.values);
            kept.volume.geometry.extend_from_slice(&above.geometry);
            kept.volume.dims[2] += above.dims[2];
            kept.stamps = stamps;
        }
        let others: usize = self.kept.iter().map(Kept::bytes).sum();
        if others + kept.bytes() > self.budget_bytes {
            return Ok(None);
        }
        self.kept.push(kept);
        Ok(self.kept.last().map(|k| &k.volume))
    }
}

/// Finite min and max of `values` (None when all NaN).
pub fn finite_range(values: &[f32]) -> Option<(f32, f32)> {
    let mut it = values.iter().copied().filter(|v| v.is_finite());
    let first = it.next()?;
    Some(it.fold((first, first), |(lo, hi), v| (lo.min(v), hi.max(v))))
}

/// Layers a page of a [`PageTable`] spans (levels halve x and y only, so every level's
/// page is this deep).
pub const PAGE_Z: usize = 16;
/// A [`PageTable`] entry for a page with no data in the pool: its voxels read as
/// [`NO_DATA`].
pub const NO_PAGE: u32 = u32::MAX;
/// Bits of a [`PageTable`] entry that hold the page's level above the volume's.
const SHIFT_BITS: u32 = 28;

/// Where each page of a volume lies in the pool, and at which level: the volume's voxels
/// are those of its finest level, in pages of `side` x `side` x [`PAGE_Z`] (`side` a
/// power of two); a page `d`
/// levels coarser holds `(side >> d)^2 x PAGE_Z` voxels, each covering `2^d x 2^d` of
/// the volume's. Keep in sync with `locate` in the shader.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PageTable {
    /// Page side in x and y, voxels of the volume.
    pub side: u32,
    /// Pages along x, y and z.
    pub grid: [u32; 3],
    /// Where voxel (0, 0) of the volume lies in its page (a crop that does not start on a
    /// page edge), x and y.
    pub offset: [u32; 2],
    /// Per page (x fastest): `d << 28 | first voxel / 16`, or [`NO_PAGE`].
    pub entries: Vec<u32>,
}

impl PageTable {
    /// An entry for a page `d` levels coarser than the volume starting at pool voxel
    /// `first` (a multiple of 16, as every page's size is).
    pub fn entry(d: u32, first: usize) -> u32 {
        debug_assert!(first.is_multiple_of(16) && d < 16);
        d << SHIFT_BITS | (first / 16) as u32
    }

    /// The pool voxel of volume voxel (i, j, k), None in a page with no data.
    #[inline]
    pub fn locate(&self, i: usize, j: usize, k: usize) -> Option<usize> {
        // Sides are powers of two: shifts and masks, as in the shader.
        let (sh, mask) = (self.side.trailing_zeros(), self.side as usize - 1);
        let (gi, gj) = (i + self.offset[0] as usize, j + self.offset[1] as usize);
        let page = ((k / PAGE_Z) * self.grid[1] as usize + (gj >> sh)) * self.grid[0] as usize
            + (gi >> sh);
        let (d, first) = Self::decode(*self.entries.get(page)?)?;
        let s = self.side as usize >> d;
        let (li, lj) = ((gi & mask) >> d, (gj & mask) >> d);
        Some(first + ((k % PAGE_Z) * s + lj) * s + li)
    }

    /// A page's level above the volume's and first pool voxel; None for [`NO_PAGE`].
    #[inline]
    pub fn decode(e: u32) -> Option<(u32, usize)> {
        (e != NO_PAGE).then(|| (e >> SHIFT_BITS, (e & ((1 << SHIFT_BITS) - 1)) as usize * 16))
    }
}

/// The quantised volume as the raymarchers read it (GPU buffers and CPU alike): u16 values
/// packed two to a u32 (low half first), geometry packed four to a u32; either one block,
/// x fastest, or pages at mixed levels found through a [`PageTable`]. Immutable once
/// built: its `id` lets a GPU context keep the uploaded copy across frames.
#[derive(Debug, Clone)]
pub struct Packed {
    pub dims: [usize; 3],
    values: Vec<u32>,
    geometry: Vec<u32>,
    with_geometry: bool,
    pages: Option<PageTable>,
    pub quant: Quantizer,
    id: u64,
}

/// `values` quantised, two to a word.
fn pack_values(values: &[f32], quant: Quantizer) -> Vec<u32> {
    let mut words = vec![0u32; values.len().div_ceil(2)];
    words
        .par_iter_mut()
        .zip(values.par_chunks(2))
        .with_min_len(1 << 14)
        .for_each(|(w, pair)| {
            *w = pair
                .iter()
                .enumerate()
                .fold(0, |w, (k, &x)| w | (quant.quantize(x) as u32) << (k * 16));
        });
    words
}

/// A part mask (`n` voxels, empty for none) as bytes of 0 or 255, four to a word.
fn pack_geometry(mask: &[u8], n: usize) -> Vec<u32> {
    let mut words = vec![0u32; n.div_ceil(4)];
    if mask.len() == n {
        words
            .par_iter_mut()
            .zip(mask.par_chunks(4))
            .with_min_len(1 << 14)
            .for_each(|(w, quad)| {
                *w = quad
                    .iter()
                    .enumerate()
                    .fold(0, |w, (k, &g)| w | (u32::from(g != 0) * 255) << (k * 8));
            });
    }
    words
}

fn next_id() -> u64 {
    static NEXT_ID: AtomicU64 = AtomicU64::new(1);
    NEXT_ID.fetch_add(1, Ordering::Relaxed)
}

impl Packed {
    pub fn new(v: &Volume, quant: Quantizer) -> Packed {
        Packed {
            dims: v.dims,
            values: pack_values(&v.values, quant),
            geometry: pack_geometry(&v.geometry, v.len()),
            with_geometry: v.has_geometry(),
            pages: None,
            quant,
            id: next_id(),
        }
    }

    /// A whole volume from its packed words (as [`Packed::words`] gives them; the
    /// geometry's may be empty without a part mask); None when their counts do not fit
    /// `dims`.
    pub fn from_words(
        dims: [usize; 3],
        values: Vec<u32>,
        mut geometry: Vec<u32>,
        with_geometry: bool,
        quant: Quantizer,
    ) -> Option<Packed> {
        let n = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d))?;
        if geometry.is_empty() && !with_geometry {
            geometry = vec![0; n.div_ceil(4)];
        }
        (values.len() == n.div_ceil(2) && geometry.len() == n.div_ceil(4)).then(|| Packed {
            dims,
            values,
            geometry,
            with_geometry,
            pages: None,
            quant,
            id: next_id(),
        })
    }

    /// A paged volume of `dims` voxels: the pool's values (and part mask, or empty) page
    /// after page as `table` places them.
    pub fn paged(
        dims: [usize; 3],
        pool: &[f32],
        pool_geometry: &[u8],
        table: PageTable,
        quant: Quantizer,
    ) -> Packed {
        Packed {
            dims,
            values: pack_values(pool, quant),
            geometry: pack_geometry(pool_geometry, pool.len()),
            with_geometry: !pool.is_empty() && pool_geometry.len() == pool.len(),
            pages: Some(table),
            quant,
            id: next_id(),
        }
    }

    /// The packed value and geometry words, as uploaded to the GPU.
    pub fn words(&self) -> (&[u32], &[u32]) {
        (&self.values, &self.geometry)
    }

    /// The page table of a paged volume.
    pub fn pages(&self) -> Option<&PageTable> {
        self.pages.as_ref()
    }

    /// Whether a part mask was packed with the values.
    pub fn has_geometry(&self) -> bool {
        self.with_geometry
    }

    /// Unique per built volume (clones share it: their contents are equal).
    pub fn id(&self) -> u64 {
        self.id
    }

    /// Where voxel (i, j, k) lies in the packed words; None where a page holds no data.
    #[inline]
    pub fn locate(&self, i: usize, j: usize, k: usize) -> Option<usize> {
        match &self.pages {
            None => Some((k * self.dims[1] + j) * self.dims[0] + i),
            Some(t) => t.locate(i, j, k),
        }
    }

    /// The value of voxel (i, j, k) ([`NO_DATA`] in a page with no data).
    #[inline]
    pub fn value_at(&self, i: usize, j: usize, k: usize) -> u16 {
        self.locate(i, j, k).map_or(NO_DATA, |idx| self.value(idx))
    }

    /// The value at a packed index (see [`Packed::locate`]).
    #[inline]
    pub fn value(&self, idx: usize) -> u16 {
        ((self.values[idx >> 1] >> ((idx & 1) * 16)) & 0xffff) as u16
    }

    #[inline]
    pub fn geometry(&self, idx: usize) -> u8 {
        ((self.geometry[idx >> 2] >> ((idx & 3) * 8)) & 0xff) as u8
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    #[test]
    fn quantisation_keeps_the_mapping() {
        let q = Quantizer::HEIGHTS;
        assert_eq!(q.quantize(f32::NAN), NO_DATA);
        assert_eq!(q.quantize(-0.2), 1);
        assert_eq!(q.quantize(0.2), 65535);
        assert_eq!(q.quantize(5.0), 65535);
        assert_eq!(q.quantize(0.0), 32768);
        for v in [-0.1234f32, 0.0456, 0.1999] {
            let back = q.value_mm(q.quantize(v));
            assert!(
                (back - v as f64).abs() <= q.step_mm() / 2.0 + 1e-9,
                "{v} -> {back}"
            );
        }
    }

    /// Pages of side 4 over a volume starting one voxel into its first page: a level-0
    /// page, one a level coarser, a missing one and one two levels coarser.
    #[test]
    fn the_page_table_finds_each_voxel_in_its_page() {
        let t = PageTable {
            side: 4,
            grid: [2, 1, 2],
            offset: [1, 0],
            entries: vec![
                PageTable::entry(0, 0),
                PageTable::entry(1, 256),
                NO_PAGE,
                PageTable::entry(2, 320),
            ],
        };
        assert_eq!(t.locate(0, 0, 0), Some(1));
        assert_eq!(t.locate(2, 3, 5), Some((5 * 4 + 3) * 4 + 3));
        assert_eq!(t.locate(3, 0, 0), Some(256));
        assert_eq!(t.locate(4, 1, 0), Some(256));
        assert_eq!(t.locate(6, 3, 15), Some(256 + (15 * 2 + 1) * 2 + 1));
        assert_eq!(t.locate(0, 0, 16), None);
        assert_eq!(t.locate(4, 2, 17), Some(321));
        // Past the table: no page.
        assert_eq!(t.locate(0, 0, 32), None);
    }

    #[test]
    fn packing_round_trips() {
        let v = Volume {
            dims: [3, 1, 1],
            voxel_mm: [0.24, 0.24, 0.06],
            box_min_mm: [0.0; 3],
            values: vec![0.1, f32::NAN, -0.2],
            geometry: vec![0, 7, 0],
            first_layer: 1,
            channel: "unfused".into(),
            level: 0,
        };
        let p = Packed::new(&v, Quantizer::HEIGHTS);
        assert_eq!(p.value(1), NO_DATA);
        assert_eq!(p.value(2), 1);
        assert_eq!(p.value(0), Quantizer::HEIGHTS.quantize(0.1));
        assert_eq!((p.geometry(0), p.geometry(1), p.geometry(2)), (0, 255, 0));
    }

    /// A small store's layers, shared with the tests of the packed-volume cache.
    pub(crate) mod cache {
        use super::super::*;
        use serde_json::json;
        use stereoct_ingest::store::{LayerData, StoreHeader};
        use stereoct_ingest::{Grid, Map2, Mask2};

        pub(crate) const GRID: Grid = Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 0.24,
            nx: 7,
            ny: 5,
        };

        /// The header of a store on [`GRID`].
        pub(crate) fn header() -> StoreHeader {
            StoreHeader {
                grid: GRID,
                layer_spacing_mm: 0.06,
                first_layer: 1,
                manifest: json!({}),
                calibration: json!({}),
            }
        }

        /// Layer `layer` of version `v`: unfused heights with a NaN, a part mask.
        pub(crate) fn layer(layer: u32, v: f32) -> LayerData {
            let mut unfused = Map2::nan(&GRID);
            for j in 0..GRID.ny {
                for i in 0..GRID.nx {
                    if !(i + j + layer as usize).is_multiple_of(5) {
                        unfused.set(i, j, v + 0.06 * layer as f32 + 0.001 * (i * j) as f32);
                    }
                }
            }
            let geometry =
                (0..GRID.len()).map(|k| u8::from((k + layer as usize).is_multiple_of(3)) * 255);
            LayerData {
                layer,
                fused: unfused.zip_with(&unfused, |u, _| u - 0.02),
                thickness: unfused.clone(),
                densification: unfused.clone(),
                fused_thickness: unfused.clone(),
                height: unfused.clone(),
                unfused,
                geometry: Mask2 {
                    nx: GRID.nx,
                    ny: GRID.ny,
                    data: geometry.collect(),
                },
            }
        }

        /// The kept volume `a` holds what the fresh read `b` does (and perhaps a mask `b`
        /// was read without, which renders that do not overlay it ignore).
        fn same(a: &Volume, b: &Volume) {
            assert_eq!(
                (a.dims, a.first_layer, &a.channel),
                (b.dims, b.first_layer, &b.channel)
            );
            assert_eq!((a.voxel_mm, a.box_min_mm), (b.voxel_mm, b.box_min_mm));
            let bits = |v: &Volume| v.values.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(a), bits(b));
            if b.has_geometry() {
                assert_eq!(a.geometry, b.geometry);
            }
        }

        /// Grown a layer at a time, with and without the mask, and after a layer below the
        /// top is rewritten, the kept volume is the one a fresh read gives.
        #[test]
        fn a_kept_volume_is_what_a_fresh_read_gives() {
            let dir = tempfile::tempdir().unwrap();
            let mut store = Store::create(&dir.path().join("s.zarr"), header(), false).unwrap();
            let mut cache = VolumeCache::new(1 << 20);
            let c = Channel::Unfused;
            for l in 1..=4 {
                store.write_layer(&layer(l, 0.0), json!(null)).unwrap();
                for geo in [false, true] {
                    let kept = cache.get(&store, c, (1, l), geo).unwrap().unwrap().clone();
                    same(
                        &kept,
                        &Volume::from_store(&store, c, (1, l), None, geo, 0).unwrap(),
                    );
                }
            }
            store.write_layer(&layer(2, 0.5), json!(null)).unwrap();
            let kept = cache
                .get(&store, c, (1, 4), false)
                .unwrap()
                .unwrap()
                .clone();
            let fresh = Volume::from_store(&store, c, (1, 4), None, false, 0).unwrap();
            assert!(
                fresh.values[GRID.len() + 1] > 0.5,
                "layer 2 was not rewritten"
            );
            same(&kept, &fresh);
            // Another channel is kept beside it; over the budget nothing is.
            let t = Channel::Thickness;
            let kept = cache
                .get(&store, t, (1, 4), false)
                .unwrap()
                .unwrap()
                .clone();
            same(
                &kept,
                &Volume::from_store(&store, t, (1, 4), None, false, 0).unwrap(),
            );
            let mut small = VolumeCache::new(4 * GRID.len() * 4 - 1);
            assert!(small.get(&store, c, (1, 4), false).unwrap().is_none());
            assert!(small.get(&store, c, (1, 3), false).unwrap().is_some());
        }
    }
}
