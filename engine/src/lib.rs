//! stereoct-engine: build volumes -> images and files.
//!
//! Transfer functions and colormaps, the wgpu offscreen raymarcher with its CPU reference,
//! annotations, and exports for the tools reviewers already use.

pub mod annotate;
pub mod colormap;
pub mod compare;
pub mod cpu;
pub mod detect;
pub mod export;
pub mod gpu;
pub mod maps;
pub mod plot;
pub mod png;
pub mod render;
pub mod report;
pub mod scene;
pub mod stats;
pub mod tf;
pub mod volume;
