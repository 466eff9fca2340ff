//! memseg's dedicated CPU inference runtime: a frozen network compiled once (BatchNorm folded
//! into the convolutions, weights packed for the GEMM, memory items baked in) and run on NHWC
//! maps, with the final upsampling fused into the argmax.

pub mod conv;
mod exec;
mod inverted_residual;
pub mod memory_read;
pub mod model;
pub mod onnx;
pub mod ops;
pub mod pool;
pub mod profile;
pub mod quant;
mod simd;
pub mod tensor;
pub mod winograd;

pub use conv::WinogradPolicy;
pub use model::{FastModel, Int8Layers};
pub use tensor::Feat;
