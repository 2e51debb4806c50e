//! Figures: everything drawn into an image besides the volume itself. Colormaps, the
//! drawing primitives and annotations of a render, 2-D maps of a layer, statistics plots, and
//! writing PNGs.

pub mod annotate;
pub mod colormap;
pub mod compare;
pub mod maps;
pub mod plot;
pub mod png;
