//! Surfaces on the measurement grid: the grid and its 2-D maps, scattered points resampled
//! onto it (appendix B), and the build variance metrics computed from a layer's surfaces
//! (chapter 3).

pub mod grid;
pub mod metrics;
pub mod resample;
