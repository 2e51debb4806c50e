//! Quantised volumes kept on disk between processes, so that a render of a store already
//! rendered skips the store read and the quantisation (the larger part of a one-frame
//! render's fixed cost; see `render --bench`).
//!
//! An entry is keyed by what decides its contents: the store (its path and header), the
//! channel, layers, level, crop, overlay and quantisation range asked for, and the record
//! checksums of every layer read. A layer rewritten gets new checksums, so a stale entry is
//! never found; a store without checksums is not cached, and an entry is written only if no
//! layer changed while it was read. A hit shows the layers as their records describe them
//! without reading the store's chunks: `stereoct verify` checks those. Each file holds its whole key (compared on read:
//! the file name is only a hash of it) and a crc32c of its payload; one that does not match
//! is a miss and is removed. Files are written whole under a temporary name and renamed,
//! so a reader sees a complete file or none, whatever runs at once or is killed (what a
//! killed writer leaves goes later). The oldest entries go when the directory grows past
//! its budget. Nothing here can fail a render: a cache that cannot be read or written is
//! passed by.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use serde::{Deserialize, Serialize};
use stereoct_ingest::store::Store;

use crate::render::RenderSpec;
use crate::render::volume::{Extent, Packed, Quantizer};

const MAGIC: &[u8] = b"stereoct packed volume 1\n";
/// A partial entry (a temporary file) untouched this long was left by a killed writer: a
/// live one writes a volume in seconds.
const STALE_PARTIAL: std::time::Duration = std::time::Duration::from_secs(600);
/// The default budget of the directory: a few volumes of a large build.
pub const DEFAULT_BUDGET_BYTES: u64 = 4 << 30;

/// A directory of packed volumes.
#[derive(Debug, Clone)]
pub struct PackedCache {
    dir: PathBuf,
    budget_bytes: u64,
}

/// What a file says of its payload.
#[derive(Serialize, Deserialize)]
struct Header {
    key: String,
    dims: [usize; 3],
    quant: Quantizer,
    with_geometry: bool,
    values: usize,
    geometry: usize,
    crc: u32,
    extent: ExtentFields,
}

#[derive(Serialize, Deserialize)]
struct ExtentFields {
    dims: [usize; 3],
    voxel_mm: [f64; 3],
    box_min_mm: [f64; 3],
    first_layer: u32,
    channel: String,
    levels: [usize; 2],
}

impl PackedCache {
    pub fn new(dir: impl Into<PathBuf>, budget_bytes: u64) -> PackedCache {
        PackedCache {
            dir: dir.into(),
            budget_bytes,
        }
    }

    /// The cache the environment names: `STEREOCT_CACHE=off` for none, else
    /// `STEREOCT_CACHE_DIR`, else `$XDG_CACHE_HOME/stereoct/volumes`, else
    /// `~/.cache/stereoct/volumes`; `STEREOCT_CACHE_MB` sets the budget.
    pub fn from_env() -> Option<PackedCache> {
        let var = |k| std::env::var_os(k).filter(|v| !v.is_empty());
        if var("STEREOCT_CACHE").is_some_and(|v| v.eq_ignore_ascii_case("off")) {
            return None;
        }
        let dir = var("STEREOCT_CACHE_DIR").map(PathBuf::from).or_else(|| {
            let base = var("XDG_CACHE_HOME")
                .map(PathBuf::from)
                .or_else(|| var("HOME").map(|h| Path::new(&h).join(".cache")))?;
            Some(base.join("stereoct").join("volumes"))
        })?;
        let budget = var("STEREOCT_CACHE_MB")
            .and_then(|v| v.to_str()?.parse::<u64>().ok())
            .map_or(DEFAULT_BUDGET_BYTES, |mb| mb << 20);
        Some(PackedCache::new(dir, budget))
    }

    /// [`PackedCache::from_env`], read once a process.
    pub fn global() -> Option<&'static PackedCache> {
        static CACHE: OnceLock<Option<PackedCache>> = OnceLock::new();
        CACHE.get_or_init(PackedCache::from_env).as_ref()
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The key of the whole-volume read of `spec` from `store` at `level`; None when a
    /// layer has no record checksums (nothing would notice it change).
    pub fn key(
        store: &Store,
        spec: &RenderSpec,
        layers: (u32, u32),
        level: usize,
    ) -> Option<String> {
        let sums = (layers.0..=layers.1)
            .map(|l| {
                let r = store.record(l)?;
                let sums = if level == 0 {
                    r.checksums.as_ref()?
                } else {
                    r.level_checksums.as_ref()?.get(&(level as u32))?
                };
                Some(format!("{l}:{sums:?}"))
            })
            .collect::<Option<Vec<_>>>()?;
        Some(format!(
            "stereoct {}\nstore {}\nheader {:?}\nlevel grid {:?}\nchannel {} layers {}..{} level {level} crop {:?} geometry {} quant {:?}\n{}",
            env!("CARGO_PKG_VERSION"),
            store.path().display(),
            store.header(),
            store.level_grid(level),
            spec.channel,
            layers.0,
            layers.1,
            spec.crop_mm,
            spec.geometry.overlay,
            spec.quant_range_um,
            sums.join("\n"),
        ))
    }

    fn path_of(&self, key: &str) -> PathBuf {
        let a = crc32c::crc32c(key.as_bytes());
        let b = crc32c::crc32c_append(0x9e37_79b9, key.as_bytes());
        self.dir.join(format!("{a:08x}{b:08x}.vol"))
    }

    /// The volume kept under `key`, if a whole and matching one is.
    pub fn get(&self, key: &str) -> Option<(Packed, Extent)> {
        let path = self.path_of(key);
        let mut file = std::fs::File::open(&path).ok()?;
        let len = file.metadata().ok()?.len();
        match decode(&mut file, len, key) {
            Decoded::Hit(packed, extent) => {
                // Recently used entries are the last to go.
                if let Ok(f) = std::fs::File::options().append(true).open(&path) {
                    let _ = f.set_modified(std::time::SystemTime::now());
                }
                Some((*packed, extent))
            }
            Decoded::OtherKey => None,
            Decoded::Damaged => {
                let _ = std::fs::remove_file(&path);
                None
            }
        }
    }

    /// Keeps `packed` (a whole volume) under `key`; a cache that cannot be written is left
    /// as it is.
    pub fn put(&self, key: &str, packed: &Packed, extent: &Extent) {
        if packed.pages().is_some() {
            return;
        }
        let _ = self.write(key, packed, extent);
        self.evict();
    }

    fn write(&self, key: &str, packed: &Packed, extent: &Extent) -> std::io::Result<()> {
        std::fs::create_dir_all(&self.dir)?;
        let (values, mut geometry) = packed.words();
        if !packed.has_geometry() {
            geometry = &[]; // zeros, made again on reading
        }
        let crc = crc32c::crc32c_append(crc32c::crc32c(&le_bytes(values)), &le_bytes(geometry));
        let header = Header {
            key: key.to_string(),
            dims: packed.dims,
            quant: packed.quant,
            with_geometry: packed.has_geometry(),
            values: values.len(),
            geometry: geometry.len(),
            crc,
            extent: ExtentFields {
                dims: extent.dims,
                voxel_mm: extent.voxel_mm,
                box_min_mm: extent.box_min_mm,
                first_layer: extent.first_layer,
                channel: extent.channel.clone(),
                levels: extent.levels,
            },
        };
        let head = serde_json::to_vec(&header).map_err(std::io::Error::other)?;
        let mut tmp = tempfile::NamedTempFile::new_in(&self.dir)?;
        tmp.write_all(MAGIC)?;
        tmp.write_all(&(head.len() as u64).to_le_bytes())?;
        tmp.write_all(&head)?;
        tmp.write_all(&le_bytes(values))?;
        tmp.write_all(&le_bytes(geometry))?;
        tmp.persist(self.path_of(key)).map_err(|e| e.error)?;
        Ok(())
    }

    /// Removes the least recently used entries while the directory is over its budget.
    /// Also removes what a writer killed mid-entry left ([`STALE_PARTIAL`] untouched).
    fn evict(&self) {
        let Ok(rd) = std::fs::read_dir(&self.dir) else {
            return;
        };
        let now = std::time::SystemTime::now();
        let mut entries: Vec<(std::time::SystemTime, u64, PathBuf)> = Vec::new();
        for e in rd.flatten() {
            let (path, Ok(m)) = (e.path(), e.metadata()) else {
                continue;
            };
            let Ok(modified) = m.modified() else {
                continue;
            };
            if path.extension().is_some_and(|x| x == "vol") {
                entries.push((modified, m.len(), path));
            } else if e.file_name().to_string_lossy().starts_with(".tmp")
                && now.duration_since(modified).unwrap_or_default() > STALE_PARTIAL
            {
                let _ = std::fs::remove_file(&path);
            }
        }
        entries.sort();
        let mut total: u64 = entries.iter().map(|e| e.1).sum();
        for (_, len, path) in entries {
            if total <= self.budget_bytes {
                break;
            }
            if std::fs::remove_file(&path).is_ok() {
                total -= len;
            }
        }
    }
}

/// Words as little-endian bytes (the file's order), without a copy where that is the
/// machine's.
fn le_bytes(words: &[u32]) -> std::borrow::Cow<'_, [u8]> {
    if cfg!(target_endian = "little") {
        std::borrow::Cow::Borrowed(bytemuck::cast_slice(words))
    } else {
        std::borrow::Cow::Owned(words.iter().flat_map(|w| w.to_le_bytes()).collect())
    }
}

enum Decoded {
    Hit(Box<Packed>, Extent),
    /// A whole entry of another key under the same name (a hash collision).
    OtherKey,
    /// Not an entry this build wrote whole.
    Damaged,
}

/// Reads an entry of `len` bytes. The words go straight from the file into the volume's
/// arrays: a copy through one buffer of the whole file took 14 ms of a one-frame render's
/// 30 ms load.
fn decode(file: &mut impl Read, len: u64, key: &str) -> Decoded {
    let mut magic = [0u8; MAGIC.len()];
    let mut head_len = [0u8; 8];
    if file.read_exact(&mut magic).is_err()
        || magic != MAGIC
        || file.read_exact(&mut head_len).is_err()
    {
        return Decoded::Damaged;
    }
    let head_len = u64::from_le_bytes(head_len);
    let Some(payload_len) = len
        .checked_sub(MAGIC.len() as u64 + 8)
        .and_then(|rest| rest.checked_sub(head_len))
    else {
        return Decoded::Damaged;
    };
    let mut head = vec![0u8; head_len as usize];
    if file.read_exact(&mut head).is_err() {
        return Decoded::Damaged;
    }
    let Ok(h) = serde_json::from_slice::<Header>(&head) else {
        return Decoded::Damaged;
    };
    let words = h
        .values
        .checked_add(h.geometry)
        .and_then(|n| n.checked_mul(4));
    if words.is_none_or(|w| w as u64 != payload_len) {
        return Decoded::Damaged;
    }
    let mut read_words = |n: usize| -> Option<Vec<u32>> {
        let mut w = vec![0u32; n];
        file.read_exact(bytemuck::cast_slice_mut(&mut w)).ok()?;
        Some(w)
    };
    let (Some(mut v), Some(mut g)) = (read_words(h.values), read_words(h.geometry)) else {
        return Decoded::Damaged;
    };
    let crc = crc32c::crc32c_append(
        crc32c::crc32c(bytemuck::cast_slice(&v)),
        bytemuck::cast_slice(&g),
    );
    if crc != h.crc {
        return Decoded::Damaged;
    }
    if h.key != key {
        return Decoded::OtherKey;
    }
    if cfg!(target_endian = "big") {
        for w in v.iter_mut().chain(g.iter_mut()) {
            *w = u32::from_le(*w);
        }
    }
    let Some(packed) = Packed::from_words(h.dims, v, g, h.with_geometry, h.quant) else {
        return Decoded::Damaged;
    };
    let e = h.extent;
    Decoded::Hit(
        Box::new(packed),
        Extent {
            dims: e.dims,
            voxel_mm: e.voxel_mm,
            box_min_mm: e.box_min_mm,
            first_layer: e.first_layer,
            channel: e.channel,
            levels: e.levels,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::pages::TileCache;
    use crate::render::volume::tests::cache::{header, layer};
    use crate::render::{Prepared, load_with};
    use serde_json::json;

    fn store(dir: &Path, layers: u32) -> Store {
        let mut s = Store::create(&dir.join("s.zarr"), header(), false).unwrap();
        for l in 1..=layers {
            s.write_layer(&layer(l, 0.0), json!(null)).unwrap();
        }
        s
    }

    fn spec(geometry: bool) -> RenderSpec {
        let mut s = RenderSpec {
            channel: "unfused".into(),
            ..RenderSpec::default()
        };
        s.geometry.overlay = geometry;
        s
    }

    fn load(store: &Store, spec: &RenderSpec, disk: Option<&PackedCache>) -> Prepared {
        load_with(store, spec, None, &TileCache::new(1 << 20), disk).unwrap()
    }

    fn entries(dir: &Path) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
            .map(|rd| rd.flatten().map(|e| e.path()).collect())
            .unwrap_or_default();
        v.sort();
        v
    }

    /// The same words, quantisation and extent.
    fn same(a: &Prepared, b: &Prepared) {
        assert_eq!(a.packed.words(), b.packed.words());
        assert_eq!(
            (a.packed.dims, a.packed.quant),
            (b.packed.dims, b.packed.quant)
        );
        assert_eq!(a.packed.has_geometry(), b.packed.has_geometry());
        assert_eq!(a.extent, b.extent);
    }

    #[test]
    fn a_kept_volume_is_the_one_read_and_a_rewritten_layer_is_read_again() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = store(dir.path(), 3);
        let disk = PackedCache::new(dir.path().join("cache"), 1 << 30);
        for geometry in [false, true] {
            let fresh = load(&s, &spec(geometry), None);
            let first = load(&s, &spec(geometry), Some(&disk));
            same(&first, &fresh);
            let kept = load(&s, &spec(geometry), Some(&disk));
            same(&kept, &fresh);
        }
        // One entry a spec, whole files only.
        let files = entries(disk.dir());
        assert_eq!(files.len(), 2, "{files:?}");
        assert!(
            files
                .iter()
                .all(|f| f.extension().is_some_and(|x| x == "vol"))
        );
        // A rewritten layer changes its record: the next render reads it again.
        let before = load(&s, &spec(false), Some(&disk));
        s.write_layer(&layer(2, 0.5), json!(null)).unwrap();
        let s = Store::open(s.path()).unwrap();
        let after = load(&s, &spec(false), Some(&disk));
        same(&after, &load(&s, &spec(false), None));
        assert_ne!(after.packed.words().0, before.packed.words().0);
        // The entry is found by its key, which holds the layers and the quantisation.
        let key = PackedCache::key(&s, &spec(false), (1, 3), 0).unwrap();
        assert!(disk.get(&key).is_some());
        assert_ne!(
            PackedCache::key(&s, &spec(false), (1, 2), 0),
            Some(key.clone()),
            "the layers are in the key"
        );
        let mut q = spec(false);
        q.quant_range_um = Some([-50.0, 50.0]);
        assert_ne!(PackedCache::key(&s, &q, (1, 3), 0), Some(key));
    }

    #[test]
    fn a_damaged_entry_is_a_miss_and_goes() {
        let dir = tempfile::tempdir().unwrap();
        let s = store(dir.path(), 2);
        let disk = PackedCache::new(dir.path().join("cache"), 1 << 30);
        let fresh = load(&s, &spec(true), Some(&disk));
        let key = PackedCache::key(&s, &spec(true), (1, 2), 0).unwrap();
        let path = disk.path_of(&key);
        let whole = std::fs::read(&path).unwrap();
        type Damage = Box<dyn Fn(&mut Vec<u8>)>;
        let damages: [(&str, Damage); 6] = [
            (
                "a flipped payload bit",
                Box::new(|b| *b.last_mut().unwrap() ^= 4),
            ),
            ("a truncated file", Box::new(|b| b.truncate(b.len() - 3))),
            ("a word appended", Box::new(|b| b.extend([0; 4]))),
            (
                "a header length past the end",
                Box::new(|b| b[MAGIC.len()..][..8].copy_from_slice(&u64::MAX.to_le_bytes())),
            ),
            ("a flipped magic byte", Box::new(|b| b[0] ^= 1)),
            ("an empty file", Box::new(|b| b.clear())),
        ];
        for (what, damage) in damages {
            let mut b = whole.clone();
            damage(&mut b);
            std::fs::write(&path, &b).unwrap();
            assert!(disk.get(&key).is_none(), "{what} was served");
            assert!(!path.exists(), "{what} was kept");
            // The next render reads the store and keeps a whole entry again.
            same(&load(&s, &spec(true), Some(&disk)), &fresh);
            assert_eq!(std::fs::read(&path).unwrap(), whole, "{what}");
        }
        // A whole entry of another key under this name: a miss, and it stays.
        let other = key.replace("layers 1..2", "layers 1..1");
        assert!(disk.get(&other).is_none());
        assert!(path.exists());
    }

    #[test]
    fn the_least_recently_used_entries_go_past_the_budget() {
        let dir = tempfile::tempdir().unwrap();
        let s = store(dir.path(), 2);
        let probe = PackedCache::new(dir.path().join("probe"), 1 << 30);
        load(&s, &spec(false), Some(&probe));
        let size = std::fs::metadata(&entries(probe.dir())[0]).unwrap().len();
        // Room for two entries of about this size (the keys differ by a few bytes).
        let disk = PackedCache::new(dir.path().join("cache"), 2 * size + size / 2);
        let spec_at = |lo: f64| RenderSpec {
            quant_range_um: Some([lo, 100.0]),
            ..spec(false)
        };
        let key = |lo| PackedCache::key(&s, &spec_at(lo), (1, 2), 0).unwrap();
        let tick = || std::thread::sleep(std::time::Duration::from_millis(20));
        for lo in [-100.0, -90.0] {
            load(&s, &spec_at(lo), Some(&disk));
            tick();
        }
        assert!(disk.get(&key(-100.0)).is_some()); // now the most recently used
        tick();
        load(&s, &spec_at(-80.0), Some(&disk));
        assert_eq!(entries(disk.dir()).len(), 2);
        assert!(
            disk.get(&key(-90.0)).is_none(),
            "the least recently used stayed"
        );
        assert!(disk.get(&key(-100.0)).is_some() && disk.get(&key(-80.0)).is_some());
    }

    #[test]
    fn what_a_killed_writer_left_goes_once_stale() {
        let dir = tempfile::tempdir().unwrap();
        let s = store(dir.path(), 2);
        let disk = PackedCache::new(dir.path().join("cache"), 1 << 30);
        std::fs::create_dir_all(disk.dir()).unwrap();
        let partial = |name: &str, age_s: u64| {
            let p = disk.dir().join(name);
            let f = std::fs::File::create(&p).unwrap();
            let t = std::time::SystemTime::now() - std::time::Duration::from_secs(age_s);
            f.set_modified(t).unwrap();
            p
        };
        let (stale, live) = (partial(".tmpStale", 601), partial(".tmpLive", 599));
        let other = partial("notes.txt", 3600);
        load(&s, &spec(false), Some(&disk));
        assert!(!stale.exists(), "a stale partial entry stayed");
        assert!(live.exists(), "a partial entry still being written went");
        assert!(other.exists(), "a file the cache did not write went");
        assert_eq!(entries(disk.dir()).len(), 3);
    }

    #[test]
    fn words_that_do_not_fit_the_dims_are_refused() {
        let q = Quantizer::HEIGHTS;
        // 5 voxels: 3 value words, 2 geometry words.
        assert!(Packed::from_words([5, 1, 1], vec![0; 3], vec![0; 2], true, q).is_some());
        assert!(Packed::from_words([5, 1, 1], vec![0; 3], vec![], false, q).is_some());
        assert!(Packed::from_words([5, 1, 1], vec![0; 2], vec![0; 2], true, q).is_none());
        assert!(Packed::from_words([5, 1, 1], vec![0; 3], vec![0; 1], true, q).is_none());
        assert!(Packed::from_words([5, 1, 1], vec![0; 3], vec![], true, q).is_none());
        assert!(Packed::from_words([usize::MAX, 2, 1], vec![], vec![], false, q).is_none());
    }
}
