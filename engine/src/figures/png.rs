//! Writing PNGs atomically: every image the engine writes goes through here.

use std::path::Path;

/// Writes straight RGBA8 pixels as a PNG via a temporary name beside `path`, renamed into
/// place, so a failed write leaves no partial file. Creates the directory if needed. The
/// error text does not name the path; callers put it in their own error.
pub fn write_rgba(path: &Path, width: u32, height: u32, rgba: &[u8]) -> Result<(), String> {
    if rgba.len() != width as usize * height as usize * 4 {
        return Err("image buffer has the wrong size".into());
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| e.to_string())?;
    }
    let tmp = path.with_extension("png.partial");
    let written = image::save_buffer_with_format(
        &tmp,
        rgba,
        width,
        height,
        image::ExtendedColorType::Rgba8,
        image::ImageFormat::Png,
    )
    .map_err(|e| e.to_string())
    .and_then(|()| std::fs::rename(&tmp, path).map_err(|e| e.to_string()));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// Encodes straight RGBA8 pixels as PNG bytes (what an HTTP response carries).
pub fn encode_rgba(width: u32, height: u32, rgba: &[u8]) -> Result<Vec<u8>, String> {
    if rgba.len() != width as usize * height as usize * 4 {
        return Err("image buffer has the wrong size".into());
    }
    let mut out = std::io::Cursor::new(Vec::new());
    image::write_buffer_with_format(
        &mut out,
        rgba,
        width,
        height,
        image::ExtendedColorType::Rgba8,
        image::ImageFormat::Png,
    )
    .map_err(|e| e.to_string())?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_whole_files_only() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sub/a.png");
        write_rgba(&p, 2, 1, &[255, 0, 0, 255, 0, 0, 255, 255]).unwrap();
        let img = image::open(&p).unwrap().to_rgba8();
        assert_eq!(img.get_pixel(1, 0).0, [0, 0, 255, 255]);
        let e = write_rgba(&dir.path().join("b.png"), 2, 2, &[0; 4]).unwrap_err();
        assert!(e.contains("wrong size"));
        assert!(!dir.path().join("b.png").exists() && !dir.path().join("b.png.partial").exists());
    }
}
