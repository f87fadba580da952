//! The LaneGCN model: parameters by the reference's names, the forward pass recorded on a
//! tape of backend ops, and the training step.

pub mod batch_tables;
pub mod checkpoint;
pub mod config;
pub mod lanegcn;
pub mod params;
pub mod step;
pub mod tape;
pub mod torch_init;

pub use batch_tables::BatchTables;
pub use lanegcn::{loss_params, DevBatch, Forward, LaneGcn};
pub use params::{arena_order, param_specs, ParamSet};
pub use step::{adam_moments, train_step, Rejected, StepOutcome};
