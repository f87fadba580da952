//! Adapter selection and device creation for the GPU backend.

use anyhow::{anyhow, Context as _};

/// What `lanegcn info` prints about one adapter.
#[derive(Clone, Debug)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    /// The PCI bus id (e.g. `0000:01:00.0`) where the driver reports one, else empty.
    pub pci_bus_id: String,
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
    // Only the backends that can run the compute kernels are probed unless WGPU_BACKEND asks
    // for others: probing GL on a headless Linux machine prints an XDG_RUNTIME_DIR error that
    // reads like a failure, for adapters ranked after the native APIs anyway. `with_env` honours
    // WGPU_BACKEND (e.g. `vulkan` on a mixed machine, `gl` to get the GL adapter).
    let mut d = wgpu::InstanceDescriptor::new_without_display_handle();
    d.backends = wgpu::Backends::PRIMARY;
    // Where the native API reports a memory budget (DX12, Vulkan with VK_EXT_memory_budget),
    // wgpu-hal refuses buffer creation past 95% of it with an out-of-memory error, which the
    // pool's error scope turns into a clear message (wgpu-types 30 `MemoryBudgetThresholds`);
    // unset, the driver may overcommit and lose the device instead.
    d.memory_budget_thresholds.for_resource_creation = Some(95);
    wgpu::Instance::new(d.with_env())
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
        pci_bus_id: info.device_pci_bus_id.clone(),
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

/// The adapters wgpu sees, best first: hardware before software, then GL after the native
/// APIs (the same device often shows up through both), then by device type (discrete, integrated, virtual, other, CPU); otherwise in wgpu's order.
fn ranked_adapters() -> Vec<wgpu::Adapter> {
    let inst = instance();
    let mut v = pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()));
    v.sort_by_key(|a| {
        let i = a.get_info();
        (
            is_software(&i),
            i.backend == wgpu::Backend::Gl,
            type_rank(i.device_type),
        )
    });
    v
}

/// Every adapter wgpu can see, best first; `--adapter N` is an index into this list (what
/// `lanegcn info` prints).
pub fn list_adapters() -> Vec<AdapterSummary> {
    ranked_adapters().iter().map(summary).collect()
}

/// The index in `list` (best first) that `--adapter WANT` means: a number is an index, a PCI
/// bus id (`0000:01:00.0`) that adapter, anything else the first adapter whose name contains
/// it (case-insensitive); none: the best one. A `want` that matches nothing is an error
/// listing the adapters.
pub fn select_adapter(list: &[AdapterSummary], want: Option<&str>) -> anyhow::Result<usize> {
    if list.is_empty() {
        return Err(anyhow!(
            "no GPU adapter found by wgpu (install a Vulkan/Metal/DX12 driver; for a \
             software adapter on Linux install Mesa lavapipe: `apt-get install mesa-vulkan-drivers`)"
        ));
    }
    let Some(w) = want else { return Ok(0) };
    let found = match w.trim().parse::<usize>() {
        Ok(i) => (i < list.len()).then_some(i),
        Err(_) => {
            let wl = w.trim().to_lowercase();
            list.iter()
                .position(|a| !a.pci_bus_id.is_empty() && a.pci_bus_id.to_lowercase() == wl)
                .or_else(|| {
                    list.iter()
                        .position(|a| a.name.to_lowercase().contains(&wl))
                })
        }
    };
    found.ok_or_else(|| {
        anyhow!(
            "no adapter matches `{w}` (an index, a PCI bus id or a name substring); the \
             adapters:\n{}",
            adapter_lines(list)
        )
    })
}

/// One line per adapter, `INDEX: NAME (BACKEND, TYPE)`, for error messages.
fn adapter_lines(list: &[AdapterSummary]) -> String {
    list.iter()
        .enumerate()
        .map(|(i, a)| {
            format!(
                "  {i}: {} ({}, {}{}{})",
                a.name,
                a.backend,
                a.device_type,
                if a.pci_bus_id.is_empty() {
                    String::new()
                } else {
                    format!(", PCI {}", a.pci_bus_id)
                },
                if a.is_software { ", software" } else { "" }
            )
        })
        .collect::<Vec<_>>()
        .join("\n")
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
    /// Open a device on the adapter `filter` selects (else `WGPU_ADAPTER_NAME`; see
    /// `select_adapter`: an index into `list_adapters` or a name substring), otherwise on the
    /// best one. Errors clearly when there is none or nothing matches.
    pub fn new(filter: Option<&str>) -> anyhow::Result<GpuContext> {
        let adapters = ranked_adapters();
        let list: Vec<AdapterSummary> = adapters.iter().map(summary).collect();
        let env = std::env::var("WGPU_ADAPTER_NAME").ok();
        let i = select_adapter(&list, filter.or(env.as_deref()))?;
        Self::on_adapter(&adapters[i])
    }

    fn on_adapter(adapter: &wgpu::Adapter) -> anyhow::Result<GpuContext> {
        let info = adapter.get_info();
        let al = adapter.limits();
        // The kernels need at most 8 storage buffers (within the WebGPU defaults); ask for the
        // adapter's largest buffers so big batches fit, and for its workgroup memory and
        // invocations, which decide the GEMM tile shapes the device may run (tuning.rs: the
        // bigger tiles need 24 KiB and 128 invocations, past the defaults' 16 KiB and 256).
        let limits = wgpu::Limits {
            max_storage_buffer_binding_size: al.max_storage_buffer_binding_size,
            max_buffer_size: al.max_buffer_size,
            max_compute_workgroup_storage_size: al.max_compute_workgroup_storage_size,
            max_compute_invocations_per_workgroup: al.max_compute_invocations_per_workgroup,
            max_compute_workgroup_size_x: al.max_compute_workgroup_size_x,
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
