//! The GPU backend (wgpu + WGSL kernels in `shaders/`).
