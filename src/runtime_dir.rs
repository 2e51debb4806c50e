//! A private `XDG_RUNTIME_DIR` for headless runs. Mesa's Vulkan driver (through
//! libwayland) prints "error: XDG_RUNTIME_DIR is invalid or not set in the environment" twice
//! while it loads when the variable is missing; the XDG spec asks for a directory owned by
//! the user with mode 0700.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::Path;

/// Whether `path` is a usable runtime directory: absolute, a directory itself (not a
/// symlink), owned by this process's user, mode 0700.
pub fn is_valid(path: &Path) -> bool {
    path.is_absolute()
        && std::fs::symlink_metadata(path).is_ok_and(|m| {
            m.is_dir()
                && m.uid() == rustix::process::geteuid().as_raw()
                && m.permissions().mode() & 0o777 == 0o700
        })
}

/// Points `XDG_RUNTIME_DIR` at a fresh private directory (mode 0700) when it is unset or
/// not valid; the returned guard removes that directory when dropped. Must be called while
/// the process has a single thread: first thing in `main`.
#[allow(unsafe_code)]
pub fn ensure() -> Option<tempfile::TempDir> {
    if std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|v| is_valid(Path::new(&v))) {
        return None;
    }
    let dir = tempfile::Builder::new()
        .prefix("stereoct-runtime-")
        .permissions(std::fs::Permissions::from_mode(0o700))
        .tempdir()
        .ok()?;
    // SAFETY: `set_var` is unsound only when another thread reads or writes the environment
    // at the same time. `main` calls this before anything has started a thread (no rayon
    // pool, no GPU instance, no progress bar yet), so no other thread exists.
    unsafe { std::env::set_var("XDG_RUNTIME_DIR", dir.path()) };
    Some(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_private_directory_of_ours_is_valid() {
        let dir = tempfile::tempdir().unwrap();
        let set = |p: &Path, mode| {
            std::fs::set_permissions(p, std::fs::Permissions::from_mode(mode)).unwrap()
        };
        let private = dir.path().join("private");
        std::fs::create_dir(&private).unwrap();
        set(&private, 0o700);
        assert!(is_valid(&private));
        // Readable by others, or only by the group: not private.
        set(&private, 0o755);
        assert!(!is_valid(&private));
        set(&private, 0o750);
        assert!(!is_valid(&private));
        set(&private, 0o700);
        // A file, a symlink to a good directory, a missing path, a relative path.
        let file = dir.path().join("file");
        std::fs::write(&file, b"").unwrap();
        set(&file, 0o700);
        assert!(!is_valid(&file));
        let link = dir.path().join("link");
        std::os::unix::fs::symlink(&private, &link).unwrap();
        assert!(!is_valid(&link));
        assert!(!is_valid(&dir.path().join("missing")));
        assert!(!is_valid(Path::new("relative")));
    }
}
