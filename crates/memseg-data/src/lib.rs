//! Datasets (synthetic, RUGD, RELLIS-3D, a folder of one's own), palettes, the synthetic off-road generator, augmentation and batch loading.

pub mod augment;
pub mod check;
pub mod convert;
pub mod dataset;
pub mod folder;
pub mod io;
pub mod kind;
pub mod layout_frames;
pub mod loader;
pub mod palette;
pub mod photometric;
pub mod rellis;
pub mod rugd;
pub mod synth;

pub use dataset::{Decoded, IdMap, LabelEncoding, Sample, SegDataset};
pub use kind::DatasetKind;
pub use palette::{ClassInfo, IGNORE, Palette};
