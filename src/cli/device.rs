//! `--device cpu|gpu` and `--adapter`, resolved to a backend in `open_device` by the one
//! device policy of the library (`lanegcn::device`), which the examples share.

use anyhow::Result;
use clap::ValueEnum;
use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::gpu::{list_adapters, GpuBackend};
use lanegcn::device;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Device {
    /// The best hardware GPU adapter; when only a software one exists (lavapipe,
    /// SwiftShader, WARP), the CPU backend, which is faster, with a notice. --adapter names
    /// any adapter, software ones too.
    Gpu,
    /// The CPU reference backend (multi-threaded).
    Cpu,
}

/// Where a command runs. One rule for every command: `--device gpu` (the default) is the best
/// hardware GPU adapter, else the CPU backend; `--adapter` (or WGPU_ADAPTER_NAME) picks an
/// adapter by index or name, software or not, and one that matches nothing is an error.
#[derive(clap::Args, Clone, Debug)]
pub struct DeviceArgs {
    /// Backend: `gpu` (the best hardware adapter; the CPU backend when there is none, see
    /// `lanegcn info`) or `cpu`.
    #[arg(long, value_enum, default_value_t = Device::Gpu)]
    pub device: Device,
    /// GPU adapter: an index into `lanegcn info`'s list, a PCI bus id or a name substring; a
    /// named software adapter is used as it is.
    #[arg(long, value_name = "ADAPTER", env = "WGPU_ADAPTER_NAME")]
    pub adapter: Option<String>,
    /// GPU memory the buffer pool keeps within (e.g. 6G or 6000M; default: no limit but the
    /// device's). A step whose live tensors need more fails with advice.
    #[arg(long, value_name = "BYTES", env = "LANEGCN_GPU_MEMORY", value_parser = parse_memory)]
    pub gpu_memory: Option<u64>,
}

/// clap value parser of a memory size (6G, 6000M, 512K, bytes).
pub fn parse_memory(s: &str) -> std::result::Result<u64, String> {
    let why = match lanegcn::backend::gpu::parse_bytes(s) {
        Some(0) => "0 bytes leaves no memory to run in".to_string(),
        Some(b) => return Ok(b),
        None => format!("`{s}` is not a size like 6G or 6000M"),
    };
    // clap's message names only the option: a value from the environment names the variable.
    if std::env::var("LANEGCN_GPU_MEMORY").is_ok_and(|v| v.trim() == s.trim()) {
        return Err(format!(
            "{why} (from LANEGCN_GPU_MEMORY={s}): set LANEGCN_GPU_MEMORY to a size, or unset it"
        ));
    }
    Err(why)
}

/// The backend a command runs on.
pub enum Dev {
    Cpu(CpuBackend<f32>),
    // Boxed: the GPU backend's state is large next to the CPU backend's.
    Gpu(Box<GpuBackend>),
}

impl Dev {
    pub fn is_cpu(&self) -> bool {
        matches!(self, Dev::Cpu(_))
    }
}

/// The device policy (`lanegcn::device`, which the examples use too). `--device gpu` with
/// `--adapter` (or WGPU_ADAPTER_NAME): that adapter, or an error listing the adapters when
/// nothing matches (never a silent fallback). Without one: the best adapter; when it is a
/// software one, or there is no usable adapter, the CPU backend (a one-line notice says why
/// and how to force the adapter). `--gpu-memory` sets the buffer pool's budget.
pub fn open_device(args: &DeviceArgs) -> Result<Dev> {
    Ok(match open_policy(args)? {
        Dev::Gpu(mut g) => {
            if args.gpu_memory.is_some() {
                g.set_memory_budget(args.gpu_memory);
            }
            Dev::Gpu(g)
        }
        cpu => cpu,
    })
}

fn open_policy(args: &DeviceArgs) -> Result<Dev> {
    if args.device == Device::Cpu {
        return Ok(Dev::Cpu(CpuBackend::new()));
    }
    let want = args
        .adapter
        .clone()
        .filter(|a| !a.trim().is_empty())
        .or_else(device::adapter_from_env);
    if want.is_some() {
        return match device::open(want.as_deref(), device::Software::Allow)? {
            Ok(g) => Ok(Dev::Gpu(Box::new(g))),
            Err(a) => anyhow::bail!("the software adapter {} was refused", a.name),
        };
    }
    match device::open(None, device::Software::Refuse) {
        Ok(Ok(g)) => Ok(Dev::Gpu(Box::new(g))),
        Ok(Err(best)) => {
            eprintln!(
                "device: only a software adapter ({}) was found; running on the CPU backend instead (--adapter 0 or --adapter \"{}\" uses it anyway)",
                best.name, best.name
            );
            Ok(Dev::Cpu(CpuBackend::new()))
        }
        Err(e) => {
            eprintln!("device: no usable GPU ({e:#}); running on the CPU backend");
            Ok(Dev::Cpu(CpuBackend::new()))
        }
    }
}

/// `open_device` for one rank of a data-parallel run (`train` under MPI). Alone: exactly
/// `open_device(args)`. With several ranks and `--device gpu`, the
/// rank with node-local index i takes the i-th hardware adapter of its machine (best first)
/// whose name contains `--adapter` (or WGPU_ADAPTER_NAME; a named software adapter counts
/// too), so every rank has its own device (`device::choose_for_rank`). Without a hardware
/// adapter and none named, every rank runs on the CPU backend, as one process would.
pub fn open_rank_device(args: &DeviceArgs, coll: &dyn lanegcn::dist::Collective) -> Result<Dev> {
    if coll.size() == 1 || args.device == Device::Cpu {
        return open_device(args);
    }
    let want = args.adapter.clone().or_else(device::adapter_from_env);
    let local = lanegcn::dist::local_rank(coll);
    match device::choose_for_rank(&list_adapters(), want.as_deref(), local)? {
        Some(i) => {
            let mut g = device::open_index(i)?;
            if args.gpu_memory.is_some() {
                g.set_memory_budget(args.gpu_memory);
            }
            Ok(Dev::Gpu(Box::new(g)))
        }
        None => {
            if coll.rank() == 0 {
                eprintln!("device: no hardware GPU adapter; every rank runs on the CPU backend");
            }
            Ok(Dev::Cpu(CpuBackend::new()))
        }
    }
}

pub use lanegcn::device::quiet_headless_probe;

/// `with_backend!(dev, |be| body)`: evaluate `body` with `be` bound to the backend of `dev`
/// (`&mut` CPU or GPU) inside `guarded`, so that a device fault (a tensor over the binding
/// limit, a lost device, a shader the driver rejects) ends the command with an error that says
/// what to change instead of a panic. Yields the body's value.
macro_rules! with_backend {
    ($dev:expr, |$be:ident| $body:expr) => {{
        let r = match $dev {
            $crate::cli::device::Dev::Cpu(b) => lanegcn::run::guard::guarded(|| {
                let $be = b;
                $body
            }),
            $crate::cli::device::Dev::Gpu(b) => lanegcn::run::guard::guarded(|| {
                let $be = &mut **b;
                $body
            }),
        };
        r.map_err(|e| anyhow::anyhow!("{e}\nUse a smaller --batch-size or another device."))?
    }};
}
pub(crate) use with_backend;

/// The adapters `--device gpu` chooses from, best first, with the index `--adapter` takes.
pub fn print_adapters() {
    let list = list_adapters();
    if list.is_empty() {
        println!("adapters: none found (install a Vulkan/Metal/DX12 driver; Mesa lavapipe for a software one)");
    }
    for (i, a) in list.iter().enumerate() {
        println!(
            "adapter {i}: {} | {} | {}{} | max storage binding {} MiB | workgroup memory {} KiB | {} invocations/workgroup | timestamps {}{}",
            a.name,
            a.backend,
            a.device_type,
            if a.is_software { " (software)" } else { "" },
            a.max_storage_buffer_binding_size >> 20,
            a.max_compute_workgroup_storage_size >> 10,
            a.max_compute_invocations_per_workgroup,
            if a.timestamp_query { "yes" } else { "no" },
            if a.pci_bus_id.is_empty() {
                String::new()
            } else {
                format!(" | PCI {}", a.pci_bus_id)
            }
        );
    }
    if let Some(best) = list.first() {
        if best.is_software {
            println!("--device gpu: only software adapters, so the CPU backend (the default of every command; --adapter 0 names the software one)");
        } else {
            println!(
                "--device gpu: adapter 0 ({}), the default of every command",
                best.name
            );
        }
    }
}
