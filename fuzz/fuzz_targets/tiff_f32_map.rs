//! Any bytes through the float32 height-map reader.
#![no_main]

use std::io::Cursor;
use std::path::Path;

use libfuzzer_sys::fuzz_target;
use stereoct_ingest::{Grid, Limits, formats::tiffio};

fuzz_target!(|data: &[u8]| {
    // The reader refuses a map that is not on the grid before decoding it, so take the grid
    // from the header's own claim to reach the decoder.
    let (nx, ny) = tiff::decoder::Decoder::new(Cursor::new(data))
        .and_then(|mut d| d.dimensions())
        .map_or((1, 1), |(w, h)| (w as usize, h as usize));
    let grid = Grid {
        origin_mm: [0.0, 0.0],
        spacing_mm: 0.24,
        nx,
        ny,
    };
    let _ = tiffio::parse_f32_map(Path::new("fuzz.tif"), data, &grid, &Limits::default());
});
