//! Frames of volumes larger than the memory budget, each part of the build at the
//! resolution its pixels can show: the volume is cut into pages of [`PAGE_XY`] x
//! [`PAGE_XY`] level-0 nodes x [`PAGE_Z`] layers, each page read from the store level its
//! screen footprint asks for (no finer than a node per pixel, with `level = "auto"`), and
//! pages are coarsened, farthest from the eye first, until they fit the budget. Pages are
//! cut from the store's tiles through a bounded [`TileCache`], so the next view reads
//! only the tiles it lacks. Both marchers read the same pool through the same
//! [`PageTable`], so the CPU reference stays the GPU's oracle.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use rayon::prelude::*;
use stereoct_ingest::Grid;
use stereoct_ingest::store::{Channel, NodeRect, Store, StoreError, TILE_EDGE};

use super::lod::packed_bytes;
use super::volume::{Extent, NO_PAGE, PAGE_Z, PageTable};

/// Level-0 nodes a page spans in x and y: small enough that a view mixes levels finely
/// (the full platform is 23 x 15 pages a slab), large enough that a level-4 page is still
/// 4 x 4 nodes.
pub const PAGE_XY: usize = 64;
/// The coarsest level a page is read at, relative to level 0 (a page is then one node
/// across).
pub const MAX_SHIFT: usize = 6;

/// The store level of every page of a frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PagePlan {
    /// Level-0 nodes the frame covers.
    pub rect0: NodeRect,
    pub layers: (u32, u32),
    /// Pages along x, y and z; page (0, 0) holds node (rect0.i0, rect0.j0).
    pub grid: [usize; 3],
    /// The level of each page, x fastest.
    pub levels: Vec<u8>,
    /// What the plan was made for: the levels the view's footprint asked for (before the
    /// budget coarsened any) and the budget.
    pub wanted: Vec<u8>,
    pub budget: u64,
}

/// Where the eye is, for the screen footprint and the order pages are coarsened in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eye {
    /// Camera position (perspective) or a point of the view plane (orthographic), world
    /// mm with z exaggerated.
    pub origin: [f64; 3],
    /// Unit view direction.
    pub forward: [f64; 3],
    /// mm a pixel spans: at unit distance (perspective) or everywhere (orthographic).
    pub px_mm: f64,
    pub perspective: bool,
}

/// What a plan is made from besides the eye.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanInput {
    pub rect0: NodeRect,
    pub layers: (u32, u32),
    /// The store's level count.
    pub levels: usize,
    /// Level-0 node spacing, mm.
    pub spacing_mm: f64,
    /// Layer spacing times the z exaggeration, mm.
    pub layer_mm: f64,
    /// World corner (mm, z exaggerated) of node (rect0.i0, rect0.j0) of the first layer.
    pub corner_mm: [f64; 3],
    /// Pages no finer than their pixels show (`level = "auto"`).
    pub footprint: bool,
    pub geometry: bool,
    pub budget: u64,
}

/// Voxels a page `depth` layers deep takes in the pool at `shift` levels above level 0
/// of the page grid: whole 16s, as page table entries count in them.
pub fn page_voxels(shift: usize, depth: usize) -> usize {
    let s = PAGE_XY >> shift.min(MAX_SHIFT);
    (s * s * depth).next_multiple_of(16)
}

/// Bytes a page `depth` layers deep at `level` takes in the pool.
pub fn page_bytes(level: usize, depth: usize, geometry: bool) -> u64 {
    packed_bytes(page_voxels(level, depth) as u64, geometry)
}

/// Layers of the pages of slab `pk` of a volume `nz` layers deep (the last may be short).
fn slab_depth(pk: usize, nz: usize) -> usize {
    PAGE_Z.min(nz - pk * PAGE_Z)
}

impl PagePlan {
    /// Every page of `rect0` over `layers` at `level`.
    pub fn uniform(rect0: NodeRect, layers: (u32, u32), level: u8) -> PagePlan {
        let grid = page_grid(rect0, layers);
        let levels = vec![level; grid.iter().product()];
        PagePlan {
            rect0,
            layers,
            grid,
            wanted: levels.clone(),
            levels,
            budget: u64::MAX,
        }
    }

    /// The finest level of any page: the volume's voxels are its nodes.
    pub fn base(&self) -> usize {
        self.levels.iter().copied().min().unwrap_or(0) as usize
    }

    pub fn coarsest(&self) -> usize {
        self.levels.iter().copied().max().unwrap_or(0) as usize
    }

    /// Bytes the plan's pages take in the pool.
    pub fn bytes(&self, geometry: bool) -> u64 {
        let nz = (self.layers.1 - self.layers.0 + 1) as usize;
        let per_slab = self.grid[0] * self.grid[1];
        self.levels
            .iter()
            .enumerate()
            .map(|(p, &l)| page_bytes(l as usize, slab_depth(p / per_slab, nz), geometry))
            .sum()
    }

    /// Whether this plan serves a view that `other` was made for: the same pages, the
    /// same levels asked for and the same budget. The budget's farthest-first choice is
    /// the first view's: turning the camera alone does not re-read pages.
    pub fn serves(&self, other: &PagePlan) -> bool {
        (self.rect0, self.layers, self.budget) == (other.rect0, other.layers, other.budget)
            && self.wanted == other.wanted
    }

    /// Whether every page is at one level.
    pub fn is_uniform(&self) -> bool {
        self.base() == self.coarsest()
    }

    /// The volume's node rectangle at the base level (the level-0 one rounded outward).
    pub fn base_rect(&self) -> NodeRect {
        let b = self.base();
        NodeRect {
            i0: self.rect0.i0 >> b,
            i1: self.rect0.i1.div_ceil(1 << b),
            j0: self.rect0.j0 >> b,
            j1: self.rect0.j1.div_ceil(1 << b),
        }
    }
}

/// Pages along x, y and z over level-0 nodes `r` and `layers`.
fn page_grid(r: NodeRect, layers: (u32, u32)) -> [usize; 3] {
    let nz = (layers.1 - layers.0 + 1) as usize;
    [
        r.i1.div_ceil(PAGE_XY) - r.i0 / PAGE_XY,
        r.j1.div_ceil(PAGE_XY) - r.j0 / PAGE_XY,
        nz.div_ceil(PAGE_Z),
    ]
}

/// The pages of `input` at the levels the eye asks for, within the budget; `Err` holds
/// the bytes the pages need even at the coarsest level.
pub fn plan(input: &PlanInput, eye: &Eye) -> Result<PagePlan, u64> {
    let r = input.rect0;
    let nz = (input.layers.1 - input.layers.0 + 1) as usize;
    let grid = page_grid(r, input.layers);
    let lmax = input.levels.saturating_sub(1).min(MAX_SHIFT);
    let s = input.spacing_mm;
    // Depth of each page's centre along the view.
    let depth: Vec<f64> = (0..grid[0] * grid[1] * grid[2])
        .map(|p| {
            let (pi, pj, pk) = (
                p % grid[0],
                (p / grid[0]) % grid[1],
                p / (grid[0] * grid[1]),
            );
            let node = |first: usize, page: usize, lo: usize| {
                ((first / PAGE_XY + page) * PAGE_XY) as f64 + PAGE_XY as f64 / 2.0 - lo as f64
            };
            let c = [
                input.corner_mm[0] + node(r.i0, pi, r.i0) * s,
                input.corner_mm[1] + node(r.j0, pj, r.j0) * s,
                input.corner_mm[2] + ((pk * PAGE_Z) as f64 + PAGE_Z as f64 / 2.0) * input.layer_mm,
            ];
            (0..3)
                .map(|a| (c[a] - eye.origin[a]) * eye.forward[a])
                .sum::<f64>()
        })
        .collect();
    let mut levels: Vec<u8> = depth
        .iter()
        .map(|&d| {
            if !input.footprint {
                return 0;
            }
            let px = if eye.perspective {
                eye.px_mm * d.max(s)
            } else {
                eye.px_mm
            };
            // The coarsest level whose nodes are no larger than a pixel.
            let l = if px > s {
                (px / s).log2().floor() as usize
            } else {
                0
            };
            l.min(lmax) as u8
        })
        .collect();
    let wanted = levels.clone();
    let per_slab = grid[0] * grid[1];
    let bytes = |p: usize, l: usize| page_bytes(l, slab_depth(p / per_slab, nz), input.geometry);
    let mut total: u64 = levels
        .iter()
        .enumerate()
        .map(|(p, &l)| bytes(p, l as usize))
        .sum();
    // Farthest first (ties in page order): what lies behind is partly hidden anyway.
    let mut order: Vec<usize> = (0..levels.len()).collect();
    order.sort_by(|&a, &b| depth[b].total_cmp(&depth[a]).then(a.cmp(&b)));
    while total > input.budget {
        let mut changed = false;
        for &p in &order {
            let l = levels[p] as usize;
            if l >= lmax {
                continue;
            }
            total -= bytes(p, l) - bytes(p, l + 1);
            levels[p] += 1;
            changed = true;
            if total <= input.budget {
                break;
            }
        }
        if !changed {
            return Err(total);
        }
    }
    Ok(PagePlan {
        rect0: r,
        layers: input.layers,
        grid,
        levels,
        wanted,
        budget: input.budget,
    })
}

/// A decoded tile of one layer at one level.
#[derive(Debug)]
enum Tile {
    Values(Vec<f32>),
    Mask(Vec<u8>),
}

impl Tile {
    fn bytes(&self) -> usize {
        match self {
            Tile::Values(v) => v.len() * 4,
            Tile::Mask(m) => m.len(),
        }
    }
}

/// Which tile: channel (geometry for the mask), level, layer, tile column and row, and
/// the tile's checksum in the layer's record, so a rewritten layer is never served from
/// the cache.
type TileKey = (Channel, usize, u32, usize, usize, String);

/// Decoded store tiles of one store, at most `budget` bytes, the least recently used
/// dropped first.
pub struct TileCache {
    budget: usize,
    inner: Mutex<CacheInner>,
}

#[derive(Default)]
struct CacheInner {
    tiles: HashMap<TileKey, (Arc<Tile>, u64)>,
    bytes: usize,
    clock: u64,
    hits: u64,
    misses: u64,
}

impl TileCache {
    /// What a render keeps by default: a full-platform layer's level-0 tiles are 5 MB.
    pub const DEFAULT_BUDGET: usize = 512 << 20;

    pub fn new(budget: usize) -> TileCache {
        TileCache {
            budget,
            inner: Mutex::new(CacheInner::default()),
        }
    }

    /// Tiles served from memory and tiles read, so far.
    pub fn hits_and_misses(&self) -> (u64, u64) {
        let c = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        (c.hits, c.misses)
    }

    /// Bytes held now (at most the budget).
    pub fn bytes(&self) -> usize {
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).bytes
    }

    fn tile(
        &self,
        store: &Store,
        channel: Channel,
        layer: u32,
        level: usize,
        t: (usize, usize),
    ) -> Result<Arc<Tile>, StoreError> {
        let stamp = store.tile_stamp(layer, level, channel, t);
        let key = stamp.map(|s| (channel, level, layer, t.0, t.1, s));
        if let Some(key) = &key {
            let mut c = self.inner.lock().unwrap_or_else(|e| e.into_inner());
            c.clock += 1;
            let now = c.clock;
            if let Some((tile, used)) = c.tiles.get_mut(key) {
                *used = now;
                let tile = tile.clone();
                c.hits += 1;
                return Ok(tile);
            }
            c.misses += 1;
        }
        let rect = NodeRect {
            i0: t.0 * TILE_EDGE,
            i1: (t.0 + 1) * TILE_EDGE,
            j0: t.1 * TILE_EDGE,
            j1: (t.1 + 1) * TILE_EDGE,
        };
        let tile = Arc::new(match channel {
            Channel::Geometry => Tile::Mask(store.read_geometry_region(layer, level, rect)?.data),
            c => Tile::Values(store.read_map_region(c, layer, level, rect)?.data),
        });
        if let Some(key) = key {
            self.keep(key, tile.clone());
        }
        Ok(tile)
    }

    fn keep(&self, key: TileKey, tile: Arc<Tile>) {
        let mut c = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        let add = tile.bytes();
        if add > self.budget {
            return;
        }
        while c.bytes + add > self.budget {
            let Some(oldest) = c
                .tiles
                .iter()
                .min_by_key(|(_, (_, used))| *used)
                .map(|(k, _)| k.clone())
            else {
                break;
            };
            if let Some((t, _)) = c.tiles.remove(&oldest) {
                c.bytes -= t.bytes();
            }
        }
        let now = c.clock;
        if let Some((old, _)) = c.tiles.insert(key, (tile, now)) {
            c.bytes -= old.bytes();
        }
        c.bytes += add;
    }
}

/// The pages of a plan, read: the pool's values page after page, the mask (empty
/// without), and the table that finds them.
pub struct Pages {
    pub dims: [usize; 3],
    pub pool: Vec<f32>,
    pub geometry: Vec<u8>,
    pub table: PageTable,
    pub extent: Extent,
}

/// Reads `plan`'s pages of `channel` (and the part mask when `with_geometry`) from the
/// store, through `cache`.
pub fn read(
    store: &Store,
    channel: Channel,
    plan: &PagePlan,
    with_geometry: bool,
    cache: &TileCache,
) -> Result<Pages, StoreError> {
    let base = plan.base();
    let side = PAGE_XY >> base;
    let rb = plan.base_rect();
    let nz = (plan.layers.1 - plan.layers.0 + 1) as usize;
    let [gx, gy, gz] = plan.grid;
    // Pool offsets, page after page; each slab of pages is one contiguous run.
    let mut entries = Vec::with_capacity(plan.levels.len());
    let mut slab_ends = Vec::with_capacity(gz);
    let mut next = 0usize;
    for (p, &l) in plan.levels.iter().enumerate() {
        let d = l as usize - base;
        entries.push(PageTable::entry(d as u32, next));
        next += page_voxels(l as usize, slab_depth(p / (gx * gy), nz));
        if (p + 1) % (gx * gy) == 0 {
            slab_ends.push(next);
        }
    }
    let mut pool = vec![f32::NAN; next];
    let mut geometry = vec![0u8; if with_geometry { next } else { 0 }];
    let starts: Vec<usize> = std::iter::once(0)
        .chain(slab_ends.iter().take(gz - 1).copied())
        .collect();
    let grid0 = store.header().grid;
    let grids: Vec<Grid> = (0..=plan.coarsest())
        .map(|l| store.level_grid(l).unwrap_or(grid0))
        .collect();
    // The nodes of page `page` (counted from the frame's first, `first0 / PAGE_XY`) at
    // `level` that lie in the frame's level-0 nodes `first0..last0`, and the page's first.
    let span = |first0: usize, last0: usize, page: usize, level: usize| {
        let s = PAGE_XY >> level;
        let start = (first0 / PAGE_XY + page) * s;
        let lo = start.max(first0 >> level);
        let hi = (start + s).min(last0.div_ceil(1 << level));
        (lo, hi, start)
    };
    let fill = |pk: usize, values: &mut [f32], mask: &mut [u8], slab_first: usize| {
        for k in pk * PAGE_Z..((pk + 1) * PAGE_Z).min(nz) {
            let layer = plan.layers.0 + k as u32;
            for pj in 0..gy {
                for pi in 0..gx {
                    let p = (pk * gy + pj) * gx + pi;
                    let l = plan.levels[p] as usize;
                    let Some((_, first)) = PageTable::decode(entries[p]) else {
                        continue;
                    };
                    let s = PAGE_XY >> l;
                    let (x0, x1, px0) = span(plan.rect0.i0, plan.rect0.i1, pi, l);
                    let (y0, y1, py0) = span(plan.rect0.j0, plan.rect0.j1, pj, l);
                    // Where node (i, j) of this layer lands in the slab's part of the pool.
                    let dst = |i: usize, j: usize| {
                        first - slab_first + ((k % PAGE_Z) * s + (j - py0)) * s + (i - px0)
                    };
                    for tj in y0 / TILE_EDGE..y1.div_ceil(TILE_EDGE) {
                        for ti in x0 / TILE_EDGE..x1.div_ceil(TILE_EDGE) {
                            let tw = ((ti + 1) * TILE_EDGE).min(grids[l].nx) - ti * TILE_EDGE;
                            let rows = TileRows {
                                x: (x0.max(ti * TILE_EDGE), x1.min((ti + 1) * TILE_EDGE)),
                                y: (y0.max(tj * TILE_EDGE), y1.min((tj + 1) * TILE_EDGE)),
                                at: &|i, j| (j - tj * TILE_EDGE) * tw + i - ti * TILE_EDGE,
                                to: &dst,
                            };
                            if let Tile::Values(v) =
                                &*cache.tile(store, channel, layer, l, (ti, tj))?
                            {
                                rows.copy(v, values);
                            }
                            if mask.is_empty() {
                                continue;
                            }
                            if let Tile::Mask(m) =
                                &*cache.tile(store, Channel::Geometry, layer, l, (ti, tj))?
                            {
                                rows.copy(m, mask);
                            }
                        }
                    }
                }
            }
        }
        Ok::<(), StoreError>(())
    };
    let value_slabs = slabs(&mut pool, &starts);
    let mask_slabs = if with_geometry {
        slabs(&mut geometry, &starts)
    } else {
        (0..gz).map(|_| &mut [][..]).collect()
    };
    value_slabs
        .into_par_iter()
        .zip(mask_slabs)
        .enumerate()
        .map(|(pk, (v, m))| fill(pk, v, m, starts[pk]))
        .collect::<Vec<_>>()
        .into_iter()
        .collect::<Result<(), StoreError>>()?;
    let g = store.level_grid(base).unwrap_or(grid0);
    let h = store.header();
    let dims = [rb.width(), rb.height(), nz];
    let table = PageTable {
        side: side as u32,
        grid: [gx as u32, gy as u32, gz as u32],
        offset: [(rb.i0 % side) as u32, (rb.j0 % side) as u32],
        entries,
    };
    debug_assert!(table.entries.iter().all(|&e| e != NO_PAGE));
    Ok(Pages {
        dims,
        pool,
        geometry,
        table,
        extent: Extent {
            dims,
            voxel_mm: [g.spacing_mm, g.spacing_mm, h.layer_spacing_mm],
            box_min_mm: [
                g.origin_mm[0] + (rb.i0 as f64 - 0.5) * g.spacing_mm,
                g.origin_mm[1] + (rb.j0 as f64 - 0.5) * g.spacing_mm,
                (plan.layers.0 - h.first_layer) as f64 * h.layer_spacing_mm,
            ],
            first_layer: plan.layers.0,
            channel: channel.name().to_string(),
            levels: [base, plan.coarsest()],
        },
    })
}

/// The rows of a tile that a page takes: nodes `x` by `y` (ends exclusive), found in the
/// tile at `at(i, j)` and put in the pool at `to(i, j)`.
struct TileRows<'a> {
    x: (usize, usize),
    y: (usize, usize),
    at: &'a dyn Fn(usize, usize) -> usize,
    to: &'a dyn Fn(usize, usize) -> usize,
}

impl TileRows<'_> {
    fn copy<T: Copy>(&self, tile: &[T], pool: &mut [T]) {
        let n = self.x.1 - self.x.0;
        for j in self.y.0..self.y.1 {
            let (src, dst) = ((self.at)(self.x.0, j), (self.to)(self.x.0, j));
            pool[dst..dst + n].copy_from_slice(&tile[src..src + n]);
        }
    }
}

/// `buf` cut at `starts` (ascending, the first 0) into consecutive slices.
fn slabs<'a, T>(mut buf: &'a mut [T], starts: &[usize]) -> Vec<&'a mut [T]> {
    let mut out = Vec::with_capacity(starts.len());
    let mut at = 0;
    for w in starts.windows(2) {
        let (head, tail) = buf.split_at_mut(w[1] - at);
        out.push(head);
        buf = tail;
        at = w[1];
    }
    out.push(buf);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 4 x 2 pages of 0.25 mm nodes, one slab, four levels.
    fn input(footprint: bool, budget: u64) -> PlanInput {
        PlanInput {
            rect0: NodeRect {
                i0: 0,
                i1: 256,
                j0: 0,
                j1: 128,
            },
            layers: (1, 16),
            levels: 4,
            spacing_mm: 0.25,
            layer_mm: 0.05,
            corner_mm: [0.0; 3],
            footprint,
            geometry: false,
            budget,
        }
    }

    /// Looking along +X from x = -10 mm.
    fn along_x(px_mm: f64, perspective: bool) -> Eye {
        Eye {
            origin: [-10.0, 16.0, 0.4],
            forward: [1.0, 0.0, 0.0],
            px_mm,
            perspective,
        }
    }

    const LEVEL_0: u64 = 64 * 64 * 16 * 2;

    #[test]
    fn a_page_is_as_coarse_as_a_pixel_and_no_coarser() {
        let level = |px: f64| {
            plan(&input(true, u64::MAX), &along_x(px, false))
                .unwrap()
                .levels
        };
        assert_eq!(level(0.1), vec![0; 8]);
        assert_eq!(level(0.25), vec![0; 8]);
        assert_eq!(level(0.4999), vec![0; 8]);
        assert_eq!(level(0.5), vec![1; 8]);
        assert_eq!(level(1.0), vec![2; 8]);
        assert_eq!(level(1.999), vec![2; 8]);
        // Never past the store's last level.
        assert_eq!(level(100.0), vec![3; 8]);
        // `fit` ignores the footprint.
        let fit = plan(&input(false, u64::MAX), &along_x(100.0, false)).unwrap();
        assert_eq!(fit.levels, vec![0; 8]);
    }

    #[test]
    fn in_perspective_far_pages_are_coarser() {
        // A pixel spans 0.01 mm at 1 mm: 0.25 mm (a level-0 node) at 25 mm.
        let p = plan(&input(true, u64::MAX), &along_x(0.01, true)).unwrap();
        // Page centres at x = 8, 24, 40 and 56 mm: 18, 34, 50 and 66 mm from the eye.
        assert_eq!(p.levels, vec![0, 0, 1, 1, 0, 0, 1, 1]);
    }

    #[test]
    fn over_the_budget_the_farthest_pages_go_coarse_first() {
        let eye = along_x(0.1, false);
        let one = LEVEL_0 * 3 / 4;
        // Just over: the farthest page (x column 3; of equal depths the first) goes coarse.
        let p = plan(&input(false, 8 * LEVEL_0 - 1), &eye).unwrap();
        assert_eq!(p.levels, vec![0, 0, 0, 1, 0, 0, 0, 0]);
        assert_eq!(p.bytes(false), 8 * LEVEL_0 - one);
        let p = plan(&input(false, 8 * LEVEL_0 - 2 * one - 1), &eye).unwrap();
        assert_eq!(p.levels, vec![0, 0, 1, 1, 0, 0, 0, 1]);
        // A second pass takes the far pages a level further before the near ones move.
        let all_one = 8 * (LEVEL_0 / 4);
        let p = plan(&input(false, all_one - 1), &eye).unwrap();
        assert_eq!(p.levels, vec![1, 1, 1, 2, 1, 1, 1, 1]);
        // Below the coarsest pages: the bytes they need.
        let coarsest = 8 * (LEVEL_0 / 64);
        assert_eq!(plan(&input(false, coarsest - 1), &eye), Err(coarsest));
        assert!(plan(&input(false, coarsest), &eye).is_ok());
    }

    #[test]
    fn the_last_slab_of_pages_is_only_as_deep_as_the_layers() {
        let mut i = input(false, u64::MAX);
        i.layers = (1, 20);
        let p = plan(&i, &along_x(0.1, false)).unwrap();
        assert_eq!(p.grid, [4, 2, 2]);
        assert_eq!(p.bytes(false), 8 * LEVEL_0 + 8 * (LEVEL_0 / 4));
        assert_eq!(page_voxels(6, 3), 16);
        assert_eq!(page_voxels(5, 3), 16);
        assert_eq!(page_voxels(4, 3), 48);
    }
}
