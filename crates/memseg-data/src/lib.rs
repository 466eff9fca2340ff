//! Datasets, palettes, the synthetic off-road generator, augmentation and batch loading.

pub mod augment;
pub mod dataset;
pub mod io;
pub mod loader;
pub mod palette;
pub mod rugd;
pub mod synth;

pub use dataset::{Decoded, LabelEncoding, Sample, SegDataset};
pub use palette::{ClassInfo, IGNORE, Palette};
