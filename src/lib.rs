//! lanegcn: LaneGCN (Liang et al., ECCV 2020) trained on any GPU through wgpu, with a pure-CPU
//! reference backend that serves as the oracle.

pub mod backend;
pub mod config;
pub mod data;
pub mod model;
pub mod reference_check;
