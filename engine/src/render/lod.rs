//! Which resolution levels of the store a render marches: level 0 whole where it fits the
//! memory budget (and the adapter's largest buffer), else pages at mixed levels within it
//! (see [`pages`]), and with `level = "auto"` no finer than the image can show. A
//! whole-platform build (2.2 G voxels a channel) then renders instead of failing, finest
//! where the budget allows; both backends read the same pages for the same spec, so the
//! CPU reference stays the GPU's oracle.

use serde::{Deserialize, Serialize};
use stereoct_ingest::store::{NodeRect, Store};

use super::RenderError;
use super::pages::{self, Eye, PagePlan, PlanInput};
use super::scene::{CameraSpec, camera_frame};
use super::volume::crop_nodes;

/// The memory budget of a render by default (`gpu_memory_mb`): the quantised volume of the
/// 100-layer sample is 27 MB, a whole-platform build's level 1 about 1.1 GB.
pub const DEFAULT_GPU_MEMORY_MB: u64 = 1024;

/// The level a spec asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LevelChoice {
    /// Level 0 where it fits the memory budget, else pages at mixed levels as fine as
    /// the budget allows (the default: full resolution wherever it fits).
    #[default]
    Fit,
    /// Pages no finer than the image shows (each from the coarsest level whose nodes are
    /// no larger than a pixel where it lies), within the budget.
    Auto,
    /// This level; an error if it is over the budget.
    At(usize),
}

impl LevelChoice {
    pub fn parse(s: &str) -> Option<LevelChoice> {
        match s {
            "fit" => Some(LevelChoice::Fit),
            "auto" => Some(LevelChoice::Auto),
            n => n.parse().ok().map(LevelChoice::At),
        }
    }
}

impl std::fmt::Display for LevelChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LevelChoice::Fit => f.write_str("fit"),
            LevelChoice::Auto => f.write_str("auto"),
            LevelChoice::At(n) => write!(f, "{n}"),
        }
    }
}

// In a spec file: `level = "fit"`, `level = "auto"` or `level = 2`.
impl Serialize for LevelChoice {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            LevelChoice::At(n) => s.serialize_u64(*n as u64),
            other => s.serialize_str(&other.to_string()),
        }
    }
}

impl<'de> Deserialize<'de> for LevelChoice {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            N(u64),
            S(String),
        }
        let bad = || serde::de::Error::custom("level is \"fit\", \"auto\" or a level number");
        match Raw::deserialize(d)? {
            Raw::N(n) => usize::try_from(n).map(LevelChoice::At).map_err(|_| bad()),
            Raw::S(s) => LevelChoice::parse(&s)
                .filter(|c| !matches!(c, LevelChoice::At(_)))
                .ok_or_else(bad),
        }
    }
}

/// Bytes the marchers hold for a volume of `voxels`: 16-bit values, and a byte a voxel
/// of geometry when it is overlaid (the marchers' mask words hold four).
pub fn packed_bytes(voxels: u64, geometry: bool) -> u64 {
    voxels * 2 + if geometry { voxels } else { 0 }
}

/// The finest level whose volume (`bytes[l]`, finest first) is at most `budget`.
pub fn finest_within(bytes: &[u64], budget: u64) -> Option<usize> {
    bytes.iter().position(|&b| b <= budget)
}

/// How a render reads its volume.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Reading {
    /// One level, whole.
    Whole(usize),
    /// Pages at mixed levels.
    Pages(PagePlan),
}

impl Reading {
    /// Whether what is read for this serves a view `other` was chosen for (see
    /// [`PagePlan::serves`]).
    pub fn serves(&self, other: &Reading) -> bool {
        match (self, other) {
            (Reading::Whole(a), Reading::Whole(b)) => a == b,
            (Reading::Pages(a), Reading::Pages(b)) => a.serves(b),
            _ => false,
        }
    }

    /// The finest and the coarsest level read.
    pub fn levels(&self) -> [usize; 2] {
        match self {
            Reading::Whole(l) => [*l; 2],
            Reading::Pages(p) => [p.base(), p.coarsest()],
        }
    }
}

/// What [`choose`] needs of a render besides the store.
#[derive(Debug, Clone, Copy)]
pub struct Request<'a> {
    pub choice: LevelChoice,
    pub layers: (u32, u32),
    pub crop_mm: Option<[f64; 4]>,
    pub geometry: bool,
    pub budget: u64,
    pub camera: &'a CameraSpec,
    pub size: [u32; 2],
    pub z_exaggeration: f64,
}

/// How `store` is read for `req`: a level asked for, whole; level 0 whole where it fits
/// the budget (`fit`); otherwise pages at mixed levels ([`pages::plan`]), or the one
/// level they all came to.
pub fn choose(store: &Store, req: &Request) -> Result<Reading, RenderError> {
    let grid = store.header().grid;
    let [i0, i1, j0, j1] = crop_nodes(&grid, req.crop_mm);
    let rect0 = NodeRect { i0, i1, j0, j1 };
    let nz = (req.layers.1 - req.layers.0 + 1) as usize;
    let levels = store.level_count();
    let mb = |b: u64| b.div_ceil(1 << 20);
    let path = store.path().display();
    let whole = |l: usize| {
        let g = store.level_grid(l).unwrap_or(grid);
        let [a, b, c, d] = crop_nodes(&g, req.crop_mm);
        packed_bytes(((b - a) * (d - c) * nz) as u64, req.geometry)
    };
    match req.choice {
        LevelChoice::At(l) if l >= levels => {
            return Err(RenderError::Usage(format!(
                "--level {l}: {path} has levels 0 to {}",
                levels - 1
            )));
        }
        LevelChoice::At(l) if whole(l) > req.budget => {
            return Err(RenderError::Usage(format!(
                "level {l} of {path} needs {} MB, over the render's memory budget of {} MB (--gpu-memory-mb, at most the GPU's largest buffer): choose a coarser --level (the store has levels 0 to {}), or raise --gpu-memory-mb where the GPU allows",
                mb(whole(l)),
                req.budget >> 20,
                levels - 1
            )));
        }
        LevelChoice::At(l) => return Ok(Reading::Whole(l)),
        LevelChoice::Fit if whole(0) <= req.budget => return Ok(Reading::Whole(0)),
        _ => {}
    }
    let k = req.z_exaggeration.max(1e-6);
    let h = store.header();
    let corner = [
        grid.origin_mm[0] + (i0 as f64 - 0.5) * grid.spacing_mm,
        grid.origin_mm[1] + (j0 as f64 - 0.5) * grid.spacing_mm,
        (req.layers.0 - h.first_layer) as f64 * h.layer_spacing_mm * k,
    ];
    let extent = [
        rect0.width() as f64 * grid.spacing_mm,
        rect0.height() as f64 * grid.spacing_mm,
        nz as f64 * h.layer_spacing_mm * k,
    ];
    let v = |a: [f64; 3]| glam::Vec3::new(a[0] as f32, a[1] as f32, a[2] as f32);
    let (rows, _) = camera_frame(
        v(corner),
        v(std::array::from_fn(|a| corner[a] + extent[a])),
        req.size[0],
        req.size[1],
        req.camera,
        k,
    );
    let row = |r: [f32; 4]| [r[0] as f64, r[1] as f64, r[2] as f64];
    let eye = Eye {
        origin: row(rows[0]),
        forward: row(rows[3]),
        px_mm: 2.0 * rows[2][3] as f64 / f64::from(req.size[1].max(1)),
        perspective: rows[0][3] > 0.5,
    };
    let input = PlanInput {
        rect0,
        layers: req.layers,
        levels,
        spacing_mm: grid.spacing_mm,
        layer_mm: h.layer_spacing_mm * k,
        corner_mm: corner,
        footprint: req.choice == LevelChoice::Auto,
        geometry: req.geometry,
        budget: req.budget,
    };
    let plan = pages::plan(&input, &eye).map_err(|need| {
        RenderError::Usage(format!(
            "{path} needs {} MB even from its coarsest levels, over the render's memory budget of {} MB (--gpu-memory-mb, at most the GPU's largest buffer): render fewer layers or a --crop-mm, or raise --gpu-memory-mb where the GPU allows",
            mb(need),
            req.budget >> 20
        ))
    })?;
    Ok(if plan.is_uniform() {
        Reading::Whole(plan.base())
    } else {
        Reading::Pages(plan)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_finest_level_within_the_budget_is_taken() {
        let bytes = [4000, 1000, 250];
        assert_eq!(finest_within(&bytes, 4000), Some(0));
        assert_eq!(finest_within(&bytes, 3999), Some(1));
        assert_eq!(finest_within(&bytes, 1000), Some(1));
        assert_eq!(finest_within(&bytes, 999), Some(2));
        assert_eq!(finest_within(&bytes, 249), None);
    }

    #[test]
    fn packed_bytes_count_values_and_geometry_bytes() {
        assert_eq!(packed_bytes(10, false), 20);
        assert_eq!(packed_bytes(10, true), 30);
        assert_eq!(packed_bytes(16, true), 48);
    }

    #[test]
    fn level_choices_parse_from_flags_and_spec_files() {
        assert_eq!(LevelChoice::parse("fit"), Some(LevelChoice::Fit));
        assert_eq!(LevelChoice::parse("auto"), Some(LevelChoice::Auto));
        assert_eq!(LevelChoice::parse("2"), Some(LevelChoice::At(2)));
        assert_eq!(LevelChoice::parse("-1"), None);
        #[derive(Deserialize)]
        struct S {
            level: LevelChoice,
        }
        let s = |t: &str| toml::from_str::<S>(t).map(|s| s.level);
        assert_eq!(s("level = 3").ok(), Some(LevelChoice::At(3)));
        assert_eq!(s("level = \"auto\"").ok(), Some(LevelChoice::Auto));
        assert!(s("level = \"3\"").is_err());
        assert!(s("level = -1").is_err());
    }
}
