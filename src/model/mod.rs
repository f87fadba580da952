//! The LaneGCN model: parameters by the reference's names, the forward pass recorded on a
//! tape of backend ops, and the training step.

pub mod lanegcn;
pub mod params;
pub mod tape;
pub mod torch_init;

pub use lanegcn::{loss_params, DevBatch, Forward, LaneGcn};
pub use params::{param_specs, ParamSet};
