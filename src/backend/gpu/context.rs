//! Adapter selection and device creation for the GPU backend.

use anyhow::{anyhow, Context as _};

/// What `lanegcn info` prints about one adapter.
#[derive(Clone, Debug)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    /// A CPU rasteriser (lavapipe/llvmpipe, SwiftShader, WARP): correct but slow.
    pub is_software: bool,
    pub max_storage_buffer_binding_size: u64,
    pub max_buffer_size: u64,
    pub max_compute_workgroup_storage_size: u32,
    pub max_compute_invocations_per_workgroup: u32,
    pub max_compute_workgroups_per_dimension: u32,
    pub max_storage_buffers_per_shader_stage: u32,
    pub timestamp_query: bool,
}

fn instance() -> wgpu::Instance {
    // `_from_env` honours WGPU_BACKEND etc., useful to force Vulkan on a mixed machine.
    wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env())
}

fn is_software(info: &wgpu::AdapterInfo) -> bool {
    let n = info.name.to_lowercase();
    info.device_type == wgpu::DeviceType::Cpu
        || ["llvmpipe", "lavapipe", "swiftshader", "warp", "software"]
            .iter()
            .any(|s| n.contains(s))
}

fn summary(a: &wgpu::Adapter) -> AdapterSummary {
    let info = a.get_info();
    let l = a.limits();
    AdapterSummary {
        name: info.name.clone(),
        backend: format!("{:?}", info.backend),
        device_type: format!("{:?}", info.device_type),
        driver: format!("{} {}", info.driver, info.driver_info)
            .trim()
            .to_string(),
        is_software: is_software(&info),
        max_storage_buffer_binding_size: l.max_storage_buffer_binding_size,
        max_buffer_size: l.max_buffer_size,
        max_compute_workgroup_storage_size: l.max_compute_workgroup_storage_size,
        max_compute_invocations_per_workgroup: l.max_compute_invocations_per_workgroup,
        max_compute_workgroups_per_dimension: l.max_compute_workgroups_per_dimension,
        max_storage_buffers_per_shader_stage: l.max_storage_buffers_per_shader_stage,
        timestamp_query: a.features().contains(wgpu::Features::TIMESTAMP_QUERY),
    }
}

/// Every adapter wgpu can see, for `lanegcn info`.
pub fn list_adapters() -> Vec<AdapterSummary> {
    let inst = instance();
    pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()))
        .iter()
        .map(summary)
        .collect()
}

/// Device, queue and what the kernels may rely on.
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub is_software: bool,
    pub limits: wgpu::Limits,
    /// TIMESTAMP_QUERY was granted: per-kernel timing is possible.
    pub timestamps: bool,
}

fn type_rank(t: wgpu::DeviceType) -> u32 {
    // HighPerformance first: discrete, then integrated, virtual, CPU.
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

impl GpuContext {
    /// Pick an adapter: the first whose name contains `filter` (case-insensitive; else the
    /// `WGPU_ADAPTER_NAME` env var), otherwise the most capable by device type, hardware
    /// before software. Errors clearly when there is none.
    pub fn new(filter: Option<&str>) -> anyhow::Result<GpuContext> {
        let inst = instance();
        let adapters = pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()));
        if adapters.is_empty() {
            return Err(anyhow!(
                "no GPU adapter found by wgpu (install a Vulkan/Metal/DX12 driver; for a \
                 software adapter on Linux install Mesa lavapipe: `apt-get install mesa-vulkan-drivers`)"
            ));
        }
        let env = std::env::var("WGPU_ADAPTER_NAME").ok();
        let want = filter.map(str::to_string).or(env);
        let adapter = match &want {
            Some(w) => {
                let wl = w.to_lowercase();
                adapters
                    .into_iter()
                    .find(|a| a.get_info().name.to_lowercase().contains(&wl))
                    .ok_or_else(|| {
                        let names: Vec<String> =
                            list_adapters().into_iter().map(|s| s.name).collect();
                        anyhow!("no adapter name contains `{w}`; available: {names:?}")
                    })?
            }
            None => adapters
                .into_iter()
                .min_by_key(|a| {
                    let i = a.get_info();
                    (is_software(&i) as u32, type_rank(i.device_type))
                })
                .expect("non-empty"),
        };
        let info = adapter.get_info();
        let al = adapter.limits();
        // The kernels need at most 8 storage buffers and 8 KiB of workgroup memory (within the
        // WebGPU defaults); ask for the adapter's largest buffers so big batches fit.
        let limits = wgpu::Limits {
            max_storage_buffer_binding_size: al.max_storage_buffer_binding_size,
            max_buffer_size: al.max_buffer_size,
            ..wgpu::Limits::default()
        };
        let timestamps = adapter.features().contains(wgpu::Features::TIMESTAMP_QUERY);
        let features = if timestamps {
            wgpu::Features::TIMESTAMP_QUERY
        } else {
            wgpu::Features::empty()
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("lanegcn"),
            required_features: features,
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .with_context(|| format!("requesting a device on adapter `{}`", info.name))?;
        Ok(GpuContext {
            device,
            queue,
            is_software: is_software(&info),
            info,
            limits,
            timestamps,
        })
    }
}
