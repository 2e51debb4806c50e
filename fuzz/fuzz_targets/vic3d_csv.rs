//! Any bytes through the Vic-3D CSV parser: an error is fine, a panic is not.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use stereoct_ingest::formats::vic3d::{ReadOptions, parse_csv};

fuzz_target!(|data: &[u8]| {
    // A region crop as the pipeline asks for it, so the crop branch is exercised too.
    let opts = ReadOptions {
        keep_mm: Some([-100.0, 100.0, -100.0, 100.0]),
        need_pixels: false,
    };
    let _ = parse_csv(Path::new("fuzz.csv"), data, &opts);
});
