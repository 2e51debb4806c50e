//! Any bytes through the 8-bit image and mask readers, as PNG or TIFF by their signature.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use stereoct_ingest::{Grid, Limits, formats::tiffio};

fuzz_target!(|data: &[u8]| {
    // The readers pick the decoder by extension; follow the bytes so mutations of either kind
    // reach their decoder.
    let path = if data.starts_with(b"\x89PNG") {
        Path::new("fuzz.png")
    } else {
        Path::new("fuzz.tif")
    };
    let limits = Limits::default();
    if let Ok(g) = tiffio::parse_gray8(path, data, &limits) {
        let grid = Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 0.24,
            nx: g.width,
            ny: g.height,
        };
        let _ = tiffio::parse_mask(path, data, &grid, &limits);
    }
});
