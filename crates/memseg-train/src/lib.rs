//! Training, evaluation and inference for memseg.

pub mod bootstrap;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod evaluate;
pub mod inference;
pub mod launch;
pub mod loss_scale;
pub mod metrics;
pub mod parallel;
pub mod plot;
pub mod predict;
pub mod progress;
pub mod quantize;
pub mod report;
pub mod runs;
pub mod schedule;
pub mod shifts;
pub mod step;
pub mod tensorboard;
pub mod trainer;
pub mod validate;
pub mod visual;

pub use config::Config;
pub use metrics::{ConfusionMatrix, MiouConvention, Scores};
