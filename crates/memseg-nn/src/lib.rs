//! Neural-network pieces of memseg that are not encoders or decoders: the memory module and the
//! losses segmentation training needs.

pub mod alloc;
pub mod compare;
pub mod conv;
pub mod dist;
mod flex;
pub mod loss;
pub mod memory;
pub mod norm;
pub mod precision;
pub mod resize;
pub mod simd;

pub use flex::{cpu_kernels, set_cpu_kernels};
pub use loss::{IGNORE_INDEX, masked_cross_entropy, masked_cross_entropy_sums};
pub use memory::{MaxScope, Memory, MemoryOptions, MemoryTrainOutput, Reduction, SoftmaxScope};
pub use precision::{Precision, autocast};
