//! stereoct-engine: build volumes -> images and files.
//!
//! Transfer functions and colormaps, the wgpu offscreen raymarcher with its CPU reference,
//! annotations, and exports for the tools reviewers already use.

pub mod export;
