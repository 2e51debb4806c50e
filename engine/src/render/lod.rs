//! Which resolution level of the store a render marches: the finest whose quantised volume
//! fits the memory budget (and the adapter's largest buffer), and with `level = "auto"` no
//! finer than the image can show. A whole-platform build (2.2 G voxels a channel) then
//! renders from a coarser level instead of failing; both backends take the same level for
//! the same spec, so the CPU reference stays the GPU's oracle.

use serde::{Deserialize, Serialize};
use stereoct_ingest::store::Store;

use super::RenderError;

/// The memory budget of a render by default (`gpu_memory_mb`): the quantised volume of the
/// 100-layer sample is 27 MB, a whole-platform build's level 2 about 280 MB.
pub const DEFAULT_GPU_MEMORY_MB: u64 = 1024;

/// The level a spec asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LevelChoice {
    /// The finest level within the memory budget (the default: full resolution wherever
    /// it fits).
    #[default]
    Fit,
    /// As `Fit`, and no finer than the image shows: the coarsest level with at least one
    /// node per pixel across the volume's wider side at the camera's zoom.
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

/// Bytes the marchers hold for a volume of `voxels`: 16-bit values, and one bit a voxel of
/// geometry when it is overlaid.
pub fn packed_bytes(voxels: u64, geometry: bool) -> u64 {
    voxels * 2 + if geometry { voxels.div_ceil(8) } else { 0 }
}

/// The finest level whose volume (`bytes[l]`, finest first) is at most `budget`.
pub fn finest_within(bytes: &[u64], budget: u64) -> Option<usize> {
    bytes.iter().position(|&b| b <= budget)
}

/// The coarsest level whose wider side (`widths[l]` nodes, finest first) still gives every
/// one of `pixels` a node; level 0 when even it has fewer nodes than pixels.
pub fn footprint_level(widths: &[usize], pixels: f64) -> usize {
    widths
        .iter()
        .rposition(|&w| w as f64 >= pixels)
        .unwrap_or(0)
}

/// The level of `store` a render of layers `a..=b` over `crop` (node ranges of level 0,
/// `[i0, i1, j0, j1]`) marches, under `budget` bytes.
pub fn choose_level(
    store: &Store,
    choice: LevelChoice,
    nz: usize,
    crop: [usize; 4],
    geometry: bool,
    budget: u64,
    image_px: f64,
) -> Result<usize, RenderError> {
    let [i0, i1, j0, j1] = crop;
    let (nx, ny) = (i1.saturating_sub(i0), j1.saturating_sub(j0));
    // A level's node range covering the crop: each coarse node spans 2^l level-0 nodes.
    let side = |n: usize, l: usize| n.div_ceil(1 << l).max(usize::from(n > 0));
    let levels = store.level_count();
    let bytes: Vec<u64> = (0..levels)
        .map(|l| packed_bytes((side(nx, l) * side(ny, l) * nz) as u64, geometry))
        .collect();
    let widths: Vec<usize> = (0..levels).map(|l| side(nx.max(ny), l)).collect();
    let mb = |b: u64| b.div_ceil(1 << 20);
    let over = |l: usize| {
        RenderError::Usage(format!(
            "level {l} of {} needs {} MB, over the render's memory budget of {} MB (--gpu-memory-mb, at most the GPU's largest buffer): choose a coarser --level (the store has levels 0 to {}), or raise --gpu-memory-mb where the GPU allows",
            store.path().display(),
            mb(bytes[l]),
            budget >> 20,
            levels - 1
        ))
    };
    match choice {
        LevelChoice::At(l) if l >= levels => Err(RenderError::Usage(format!(
            "--level {l}: {} has levels 0 to {}",
            store.path().display(),
            levels - 1
        ))),
        LevelChoice::At(l) if bytes[l] > budget => Err(over(l)),
        LevelChoice::At(l) => Ok(l),
        LevelChoice::Fit | LevelChoice::Auto => {
            let fit = finest_within(&bytes, budget).ok_or_else(|| over(levels - 1))?;
            Ok(match choice {
                LevelChoice::Auto => fit.max(footprint_level(&widths, image_px)),
                _ => fit,
            })
        }
    }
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
    fn the_footprint_level_keeps_a_node_per_pixel() {
        let widths = [425, 213, 107];
        assert_eq!(footprint_level(&widths, 1024.0), 0);
        assert_eq!(footprint_level(&widths, 214.0), 0);
        assert_eq!(footprint_level(&widths, 213.0), 1);
        assert_eq!(footprint_level(&widths, 108.0), 1);
        assert_eq!(footprint_level(&widths, 107.0), 2);
        assert_eq!(footprint_level(&widths, 10.0), 2);
    }

    #[test]
    fn packed_bytes_count_values_and_geometry_bits() {
        assert_eq!(packed_bytes(10, false), 20);
        assert_eq!(packed_bytes(10, true), 22);
        assert_eq!(packed_bytes(16, true), 34);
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
