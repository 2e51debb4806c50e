//! Files written under temporary names and moved into place together.

use std::fs::{self, File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use super::{ExportError, io_err};

/// Write buffer of each output file.
const BUFFER: usize = 1 << 20;

struct Entry {
    tmp: PathBuf,
    dest: PathBuf,
    /// Headers are moved last, so a header never names data that is not in place.
    header: bool,
    moved: bool,
}

/// The files of one export. Dropping it before [`Staging::commit`] removes them.
#[derive(Default)]
pub(crate) struct Staging {
    entries: Vec<Entry>,
}

/// `DIR/.NAME.partial-PID`: hidden, and named so nobody takes it for a finished file.
pub(crate) fn temp_path(dest: &Path) -> PathBuf {
    let tmp = format!("{}{}", partial_prefix(dest), std::process::id());
    match dest.parent() {
        Some(dir) => dir.join(tmp),
        None => PathBuf::from(tmp),
    }
}

/// `.NAME.partial-`, what every temporary name of `dest` starts with.
fn partial_prefix(dest: &Path) -> String {
    let name = dest
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    format!(".{name}.partial-")
}

/// Whether process `pid` may still be writing its temporary files. Only Linux's `/proc`
/// answers "no" for certain; anywhere else every process counts as running. Our own id
/// counts as gone: this runs before we create anything, so such a file is a previous
/// process's that had the same id.
fn may_be_running(pid: u32) -> bool {
    if pid == std::process::id() {
        return false;
    }
    let proc = Path::new("/proc");
    !(cfg!(target_os = "linux") && proc.join("self").exists())
        || proc.join(pid.to_string()).exists()
}

/// Removes the temporary files (or directories) of `dests` that interrupted runs left: those
/// named `.NAME.partial-PID` whose process is gone. Returns what was removed; what cannot be
/// removed stays, since it does not stop this run.
pub(crate) fn remove_stale<'a>(dests: impl IntoIterator<Item = &'a Path>) -> Vec<PathBuf> {
    let mut removed = Vec::new();
    let mut seen: Vec<&Path> = Vec::new();
    for dest in dests {
        if seen.contains(&dest) {
            continue;
        }
        seen.push(dest);
        let prefix = partial_prefix(dest);
        let dir = match dest.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        let Ok(entries) = fs::read_dir(dir) else {
            continue;
        };
        for entry in entries.flatten() {
            let name = entry.file_name();
            let Some(pid) = name
                .to_str()
                .and_then(|n| n.strip_prefix(&prefix))
                .and_then(|p| p.parse::<u32>().ok())
            else {
                continue;
            };
            if may_be_running(pid) {
                continue;
            }
            let path = entry.path();
            let gone = match fs::symlink_metadata(&path) {
                Ok(m) if m.is_dir() => fs::remove_dir_all(&path),
                Ok(_) => fs::remove_file(&path),
                Err(e) => Err(e),
            };
            if gone.is_ok() {
                removed.push(path);
            }
        }
    }
    removed
}

impl Staging {
    /// Creates the temporary file for `dest` (read-write: some formats patch what they wrote).
    pub(crate) fn create(
        &mut self,
        dest: &Path,
        header: bool,
    ) -> Result<BufWriter<File>, ExportError> {
        let tmp = temp_path(dest);
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&tmp)
            .map_err(io_err(dest))?;
        self.entries.push(Entry {
            tmp,
            dest: dest.to_path_buf(),
            header,
            moved: false,
        });
        Ok(BufWriter::with_capacity(BUFFER, file))
    }

    /// A header or sidecar written whole: the text, flushed and synced.
    pub(crate) fn write_text(&mut self, dest: &Path, text: &str) -> Result<(), ExportError> {
        let mut w = self.create(dest, true)?;
        put(&mut w, text.as_bytes(), dest)?;
        close(w, dest)
    }

    /// Moves every file into place: data files first, then headers. Returns them in that
    /// order.
    pub(crate) fn commit(mut self) -> Result<Vec<PathBuf>, ExportError> {
        let mut order: Vec<usize> = (0..self.entries.len()).collect();
        order.sort_by_key(|&i| self.entries[i].header);
        let mut moved = Vec::with_capacity(order.len());
        for i in order {
            let e = &mut self.entries[i];
            fs::rename(&e.tmp, &e.dest).map_err(io_err(&e.dest))?;
            e.moved = true;
            moved.push(e.dest.clone());
        }
        // The renames themselves survive a crash once their directories are synced.
        let mut dirs: Vec<&Path> = self
            .entries
            .iter()
            .map(|e| match e.dest.parent() {
                Some(d) if !d.as_os_str().is_empty() => d,
                _ => Path::new("."),
            })
            .collect();
        dirs.sort();
        dirs.dedup();
        for d in dirs {
            if let Ok(dir) = File::open(d) {
                // Not every platform can sync a directory; the files themselves are synced.
                let _ = dir.sync_all();
            }
        }
        Ok(moved)
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        for e in self.entries.iter().filter(|e| !e.moved) {
            let _ = fs::remove_file(&e.tmp);
        }
    }
}

/// Flushes and fsyncs a finished file; `dest` names it in errors.
pub(crate) fn close(w: BufWriter<File>, dest: &Path) -> Result<(), ExportError> {
    let file = w.into_inner().map_err(|e| io_err(dest)(e.into_error()))?;
    file.sync_all().map_err(io_err(dest))?;
    Ok(())
}

/// Writes `bytes`, naming `dest` in errors.
pub(crate) fn put(w: &mut impl Write, bytes: &[u8], dest: &Path) -> Result<(), ExportError> {
    w.write_all(bytes).map_err(io_err(dest))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temporary_names_are_hidden_and_carry_the_process_id() {
        let pid = std::process::id();
        assert_eq!(
            temp_path(Path::new("d/v.nrrd")),
            PathBuf::from(format!("d/.v.nrrd.partial-{pid}"))
        );
        assert_eq!(
            temp_path(Path::new("v.raw")),
            PathBuf::from(format!(".v.raw.partial-{pid}"))
        );
    }

    #[test]
    fn commit_moves_data_before_headers_and_drop_cleans_up() {
        let dir = tempfile::tempdir().unwrap();
        let (head, data) = (dir.path().join("h.nhdr"), dir.path().join("h.raw"));
        let mut s = Staging::default();
        s.write_text(&head, "header").unwrap();
        let mut w = s.create(&data, false).unwrap();
        put(&mut w, b"voxels", &data).unwrap();
        close(w, &data).unwrap();
        assert!(!head.exists() && temp_path(&head).exists());
        assert_eq!(s.commit().unwrap(), [data.clone(), head.clone()]);
        assert_eq!(fs::read(&head).unwrap(), b"header");
        assert_eq!(fs::read(&data).unwrap(), b"voxels");
        assert!(!temp_path(&head).exists() && !temp_path(&data).exists());

        let other = dir.path().join("o.raw");
        let mut s = Staging::default();
        s.write_text(&other, "x").unwrap();
        assert!(temp_path(&other).exists());
        drop(s);
        assert!(!temp_path(&other).exists() && !other.exists());
    }

    #[test]
    fn stale_files_of_gone_processes_only() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("v.raw");
        let p = |n: &str| dir.path().join(n);
        // No process has this id (Linux ids stay below 2^22); our own id counts as gone.
        let gone = p(".v.raw.partial-4000000000");
        let ours = temp_path(&dest);
        let other = p(".w.raw.partial-4000000000");
        let odd = p(".v.raw.partial-x");
        for f in [&gone, &ours, &other, &odd] {
            fs::write(f, b"left").unwrap();
        }
        let gone_dir = p(".v.raw.partial-4000000001");
        fs::create_dir(&gone_dir).unwrap();
        let mut removed = remove_stale([dest.as_path(), dest.as_path()]);
        removed.sort();
        let mut want = vec![gone.clone(), gone_dir.clone(), ours.clone()];
        want.sort();
        assert_eq!(removed, want);
        assert!(other.exists() && odd.exists());
        assert!(!gone.exists() && !gone_dir.exists() && !ours.exists());
        if cfg!(target_os = "linux") && Path::new("/proc/1").exists() {
            let running = p(".v.raw.partial-1");
            fs::write(&running, b"busy").unwrap();
            assert!(remove_stale([dest.as_path()]).is_empty());
            assert!(running.exists());
        }
    }
}
