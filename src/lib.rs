//! rocp-gpu: recurrent off-policy RL whose network math runs on a small backend interface
//! with two executors: WGSL compute kernels through wgpu, and a native CPU reference.
pub mod algo;
pub mod backend;
pub mod bench;
pub mod info;
pub mod lock;
pub mod metrics;
pub mod nn;
pub mod replay;
pub mod report;
pub mod store;
pub mod sweep;
pub mod train;
