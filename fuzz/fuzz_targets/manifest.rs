//! Any text through the build.toml parser, then the values derived from a manifest it accepts.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use stereoct_ingest::Manifest;

fuzz_target!(|data: &[u8]| {
    // Manifest::load reads the file as UTF-8 first; non-UTF-8 never reaches the parser.
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(m) = Manifest::parse(text, Path::new("build.toml")) {
        // What the pipeline derives from an accepted manifest must not overflow either.
        let _ = m.grid().len();
        let _ = m.spread_dir(m.last_layer);
        for pattern in [&m.files.unfused, &m.files.fused] {
            let _ = Manifest::layer_path(Path::new("b"), pattern, m.last_layer);
        }
    }
});
