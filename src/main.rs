//! `lanegcn`: a thin CLI over the library.

/// mimalloc keeps freed large blocks for reuse: the CPU backend allocates tens of MB per op, and
/// the system allocator's mmap/munmap of each one cost ~15% of a training step in page faults
/// and TLB shootdowns (measured with perf on the fixture batch).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use lanegcn::backend::cpu::CpuBackend;
use lanegcn::backend::gpu::GpuBackend;
use lanegcn::backend::Backend;
use lanegcn::config::Config;
use lanegcn::data::source::{DataSource, LoadOptions};
use lanegcn::data::Scenario;
use lanegcn::train::{NanPolicy, TrainOptions};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "lanegcn",
    version,
    about = "LaneGCN motion forecasting: train and evaluate on any GPU (wgpu) or on the CPU"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Device {
    /// The best GPU adapter found (falls back to the CPU backend when only a software adapter exists).
    Gpu,
    /// The CPU reference backend (multi-threaded).
    Cpu,
}

/// `with_backend!(device, adapter, |be| body)`: evaluate `body` with `be` bound to the chosen
/// backend (`&mut` CPU or GPU), inside `train::guarded`, so that a device fault (a tensor over
/// the binding limit, a lost device, a shader the driver rejects) ends the command with an
/// error that says what to change instead of a panic. Yields the body's value.
macro_rules! with_backend {
    ($device:expr, $adapter:expr, |$be:ident| $body:expr) => {{
        let r = match $device {
            Device::Cpu => {
                let mut b = CpuBackend::<f32>::new();
                lanegcn::train::guarded(|| {
                    let $be = &mut b;
                    $body
                })
            }
            Device::Gpu => {
                let mut b = open_gpu($adapter)?;
                lanegcn::train::guarded(|| {
                    let $be = &mut b;
                    $body
                })
            }
        };
        r.map_err(|e| anyhow::anyhow!("{e}\nUse a smaller --batch-size or another device."))?
    }};
}

#[derive(clap::Args, Clone)]
struct DataArgs {
    /// Training data: synthetic[:N[:SEED]] | av1:DIR | av2:DIR | cache:DIR.
    #[arg(long, default_value = "synthetic")]
    data: String,
    /// Map folder for av1: data (default: a map_files/ folder next to DIR or its parent).
    #[arg(long)]
    maps: Option<PathBuf>,
    /// Number of synthetic scenarios (for --data synthetic).
    #[arg(long)]
    scenarios: Option<usize>,
    /// Seed of the synthetic world and of initialisation and shuffling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Subcommand)]
enum Cmd {
    /// Train LaneGCN (default: the paper's model on the embedded synthetic world).
    Train {
        #[command(flatten)]
        data: DataArgs,
        /// Validation data (same forms as --data). Default for synthetic: a held-out synthetic set.
        #[arg(long)]
        val: Option<String>,
        #[arg(long)]
        epochs: Option<usize>,
        #[arg(long)]
        batch_size: Option<usize>,
        /// Learning rates of the step schedule, comma separated (e.g. 1e-3,1e-4).
        #[arg(long, value_delimiter = ',')]
        lr: Option<Vec<f32>>,
        /// Epochs at which the learning rate steps, comma separated (e.g. 32).
        #[arg(long, value_delimiter = ',')]
        lr_epochs: Option<Vec<f32>>,
        /// Learning-rate schedule: `step` (the reference's, default) or `cosine` (from the
        /// first --lr at epoch 0 down to the second at the --lr-epochs epoch; config key
        /// optim.schedule).
        #[arg(long, value_enum)]
        lr_schedule: Option<lanegcn::config::LrSchedule>,
        /// Rotation augmentation: rotate each training scenario's agent frame by a random angle
        /// in [−DEG, DEG] degrees, fresh per scenario and step (default 0 = off, as in the
        /// reference recipe; config key augment.rot_deg).
        #[arg(long, value_name = "DEG")]
        rot_aug: Option<f32>,
        #[arg(long, value_enum, default_value_t = Device::Gpu)]
        device: Device,
        /// Adapter name substring (also WGPU_ADAPTER_NAME).
        #[arg(long)]
        adapter: Option<String>,
        /// A TOML or JSON file with model, loss and optimiser settings (see README).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Run directory (config, metrics.jsonl, checkpoints).
        #[arg(long, default_value = "runs/latest")]
        out: PathBuf,
        /// Resume from a checkpoint (e.g. RUN_DIR/last.safetensors).
        #[arg(long, conflicts_with = "init")]
        resume: Option<PathBuf>,
        /// Start a new run from these weights instead of the seeded initialisation: a checkpoint
        /// of this project, or a safetensors file with the official LaneGCN parameter names
        /// (e.g. a converted PyTorch state_dict, or the fixture's initial weights). Adam starts
        /// fresh, at step 0.
        #[arg(long)]
        init: Option<PathBuf>,
        /// Generator of the initial weights: `torch` (default: PyTorch's MT19937 and module
        /// construction order, so `--seed S` gives exactly the weights of
        /// `torch.manual_seed(S)` + the reference's `Net(config)`) or `chacha` (the draws of
        /// earlier versions); config key init.rng.
        #[arg(long, value_enum)]
        init_rng: Option<lanegcn::config::InitRng>,
        /// Also checkpoint every N steps (0: at epoch ends only).
        #[arg(long, default_value_t = 0)]
        checkpoint_every: usize,
        #[arg(long, default_value_t = 10)]
        log_every: usize,
        #[arg(long, value_enum, default_value_t = NanPolicy::Skip)]
        on_nan: NanPolicy,
        #[arg(long, default_value_t = 20)]
        max_skipped: usize,
        /// Limit the number of training scenarios loaded.
        #[arg(long)]
        limit: Option<usize>,
    },
    /// Evaluate a checkpoint next to the constant-velocity and lane-following baselines.
    Eval {
        #[arg(long)]
        checkpoint: PathBuf,
        #[command(flatten)]
        data: DataArgs,
        #[arg(long, value_enum, default_value_t = Device::Cpu)]
        device: Device,
        #[arg(long)]
        adapter: Option<String>,
        #[arg(long, default_value_t = 32)]
        batch_size: usize,
        #[arg(long)]
        limit: Option<usize>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Compare with the official LaneGCN fixture (shared/fixtures/official_lanegcn).
    ReferenceCheck {
        #[arg(long)]
        fixture: PathBuf,
        /// The AV1 CSV folder holding the fixture's sequences (checks preprocessing too).
        #[arg(long)]
        data: Option<String>,
        #[arg(long)]
        maps: Option<PathBuf>,
        #[arg(long, value_enum, default_value_t = Device::Cpu)]
        device: Device,
        #[arg(long)]
        adapter: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// Preprocess a data source into compact binary shards (`cache:DIR` for train/eval).
    Preprocess {
        #[command(flatten)]
        data: DataArgs,
        #[arg(long)]
        out: PathBuf,
        /// Scenarios per shard.
        #[arg(long, default_value_t = 1024)]
        shard_size: usize,
    },
    /// Write the synthetic world in the Argoverse 1 format (CSVs + city XML maps).
    Synth {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 100)]
        scenarios: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Training and forward throughput on reproducible AV1-sized synthetic scenarios.
    Bench {
        #[arg(long, value_enum, default_value_t = Device::Cpu)]
        device: Device,
        #[arg(long)]
        adapter: Option<String>,
        #[arg(long, default_value_t = 4)]
        batch_size: usize,
        /// Timed steps after two warm-up steps (the figures are medians).
        #[arg(long, default_value_t = 5)]
        steps: usize,
        /// Time the official fixture's 4-scenario batch with its weights instead of synthetic
        /// AV1-sized scenarios (e.g. ../shared/fixtures/official_lanegcn).
        #[arg(long)]
        fixture: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Parameter counts, and the adapters wgpu sees.
    Info {
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Write the agent's K trajectories (world frame, best-scored first) with raw scores and
    /// probabilities: JSON (see README, "Predictions"), or for AV2 data and a .parquet FILE the
    /// Argoverse 2 submission table.
    Predict {
        #[arg(long)]
        checkpoint: PathBuf,
        #[command(flatten)]
        data: DataArgs,
        #[arg(long, value_enum, default_value_t = Device::Cpu)]
        device: Device,
        #[arg(long)]
        adapter: Option<String>,
        #[arg(long, default_value_t = 32)]
        batch_size: usize,
        #[arg(long)]
        limit: Option<usize>,
        /// Output file: .json, or .parquet (AV2 submission table; AV2 data only).
        #[arg(long)]
        out: PathBuf,
    },
    /// Plot one scenario in the agent frame: lane centerlines, past tracks, the agent's ground
    /// truth and the model's K modes (shaded by probability). SVG or PNG by extension; PNG text
    /// uses a built-in pixel font (upper case), no system font is needed.
    Plot {
        /// Checkpoint whose modes to draw (omit to plot the scene only).
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        #[command(flatten)]
        data: DataArgs,
        /// Scenario id (e.g. a file name or stem, an AV2 scenario id, a synthetic CITY#N) or its index in the source.
        #[arg(long)]
        scenario: String,
        #[arg(long, value_enum, default_value_t = Device::Cpu)]
        device: Device,
        #[arg(long)]
        adapter: Option<String>,
        /// Output file: .svg or .png.
        #[arg(long)]
        out: PathBuf,
    },
    /// Plot a run's curves from RUN_DIR/metrics.jsonl: training loss vs step, validation
    /// minADE6/minFDE6 and MR6 vs epoch. SVG or PNG by extension (PNG text: built-in pixel font).
    PlotRun {
        /// Run directory (or its metrics.jsonl).
        run_dir: PathBuf,
        /// Output file: .svg or .png.
        #[arg(long)]
        out: PathBuf,
    },
}

fn load_config(path: Option<&PathBuf>) -> Result<Config> {
    let Some(p) = path else {
        return Ok(Config::default());
    };
    let text =
        std::fs::read_to_string(p).with_context(|| format!("reading config {}", p.display()))?;
    Config::from_text(&text, p.extension().is_some_and(|e| e == "json"))
        .with_context(|| format!("{}: invalid config", p.display()))
}

fn source(
    spec: &str,
    maps: &Option<PathBuf>,
    scenarios: Option<usize>,
    seed: u64,
) -> Result<DataSource> {
    let mut s: DataSource = spec.parse()?;
    match &mut s {
        DataSource::Av1 { maps: m, .. } => *m = maps.clone(),
        DataSource::Synthetic { n, seed: sd } => {
            // An explicit `synthetic:N` wins over the default count.
            if let (Some(c), false) = (scenarios, spec.contains(':')) {
                *n = c;
            }
            if !spec.contains(':') {
                *sd = seed;
            }
        }
        _ => {}
    }
    Ok(s)
}

fn load(src: &DataSource, limit: Option<usize>, cfg: &Config) -> Result<Vec<Scenario>> {
    let t = std::time::Instant::now();
    let (sc, rep) = src.load_scenarios(&LoadOptions {
        limit,
        num_scales: Some(cfg.model.num_scales),
    })?;
    eprintln!("data {src}: {rep} ({:.1} s)", t.elapsed().as_secs_f64());
    if sc.is_empty() {
        bail!("data {src}: no scenario could be loaded");
    }
    if let Some(s) = sc
        .iter()
        .find(|s| s.obs_steps != cfg.model.obs_steps || s.pred_steps != cfg.model.pred_steps)
    {
        bail!(
            "data {src}: scenario {} has {}/{} observed/predicted steps but the model expects {}/{} (set model.obs_steps / model.pred_steps)",
            s.id, s.obs_steps, s.pred_steps, cfg.model.obs_steps, cfg.model.pred_steps
        );
    }
    Ok(sc)
}

/// `mi_option_purge_delay` of the bundled mimalloc (`mi_option_e` in `mimalloc.h`: 15 in both
/// v2 and v3); `libmimalloc-sys` does not export this one.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

fn main() {
    // mimalloc hands freed memory back to the OS 10 ms after it is freed (its purge delay), and
    // the next training step faults it back in, a transparent huge page of 2 MiB cleared per
    // fault: perf put `clear_page_erms` at 16% of a CPU training step on the fixture batch.
    // A trainer allocates the same sizes every step, so the freed memory is kept for reuse
    // (a few % faster per step, ~3% more peak memory). MIMALLOC_PURGE_DELAY=N overrides it.
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets a plain integer option of the allocator; no memory is involved.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    }
    if let Err(e) = run() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Info { config } => {
            let cfg = load_config(config.as_ref())?;
            let ps = lanegcn::model::ParamSet::zeros(&cfg.model);
            println!("parameters: {}", ps.num_elements());
            for (m, c) in ps.module_counts() {
                println!("  {m:<10} {c:>9}");
            }
            println!("parameter tensors: {}", ps.len());
            print_adapters();
            Ok(())
        }
        Cmd::ReferenceCheck {
            fixture,
            data,
            maps,
            device,
            adapter,
            json,
        } => {
            let sc = lanegcn::data::fixture::load_fixture_scenarios(&fixture)?;
            let mut items = Vec::new();
            if let Some(d) = &data {
                let DataSource::Av1 { dir, .. } = d.parse::<DataSource>()? else {
                    bail!("--data must be av1:CSV_DIR for reference-check");
                };
                items.extend(lanegcn::reference_check::check_preprocessing(
                    &fixture,
                    &dir,
                    maps.as_deref(),
                )?);
            }
            items.extend(with_backend!(device, adapter.as_deref(), |be| {
                lanegcn::reference_check::check_model(be, &fixture, &sc)
            })?);
            let ok = if json {
                let pass = items.iter().all(|i| i.pass);
                println!("{}", serde_json::json!({"items": items, "pass": pass}));
                pass
            } else {
                lanegcn::reference_check::print_items(&items)
            };
            if !ok {
                std::process::exit(2);
            }
            Ok(())
        }
        Cmd::Train {
            data,
            val,
            epochs,
            batch_size,
            lr,
            lr_epochs,
            lr_schedule,
            rot_aug,
            device,
            adapter,
            config,
            out,
            resume,
            init,
            init_rng,
            checkpoint_every,
            log_every,
            on_nan,
            max_skipped,
            limit,
        } => {
            let mut cfg = load_config(config.as_ref())?;
            if let Some(lr) = lr {
                cfg.optim.lr = lr;
            }
            if let Some(e) = lr_epochs {
                cfg.optim.lr_epochs = e;
            }
            if let Some(sch) = lr_schedule {
                cfg.optim.schedule = sch;
            }
            if let Some(r) = rot_aug {
                cfg.augment.rot_deg = r;
            }
            if let Some(r) = init_rng {
                cfg.init.rng = r;
            }
            let synthetic = data.data.starts_with("synthetic");
            // Defaults sized so the synthetic demo finishes in minutes.
            let epochs = epochs.unwrap_or(if synthetic { 4 } else { 36 });
            if synthetic && cfg.optim.lr_epochs == lanegcn::config::OptimConfig::default().lr_epochs
            {
                cfg.optim.lr_epochs = vec![(epochs as f32 * 0.8).ceil()];
            }
            if cfg.optim.lr.len() != cfg.optim.lr_epochs.len() + 1 {
                bail!("--lr needs one more value than --lr-epochs");
            }
            cfg.validate()?;
            let gpu = match device {
                Device::Cpu => None,
                Device::Gpu => match open_gpu(adapter.as_deref()) {
                    // A software adapter is slower than the CPU backend: use it only when asked by name.
                    Ok(g)
                        if g.context().is_software
                            && adapter.is_none()
                            && std::env::var_os("WGPU_ADAPTER_NAME").is_none() =>
                    {
                        eprintln!(
                            "device: only a software adapter ({}) was found; training on the CPU backend instead (name it with --adapter to use it anyway)",
                            g.context().info.name
                        );
                        None
                    }
                    Ok(g) => Some(g),
                    Err(e) => {
                        eprintln!("device: no usable GPU ({e:#}); training on the CPU backend");
                        None
                    }
                },
            };
            // The synthetic demo is sized to finish in minutes: 512 scenarios on a GPU, fewer on the CPU.
            let on_cpu = gpu.is_none();
            if synthetic && on_cpu && data.scenarios.is_none() && !data.data.contains(':') {
                eprintln!("synthetic demo on the CPU backend: 192 scenarios, batch 16 (use --scenarios / --batch-size for more)");
            }
            let bs = batch_size.unwrap_or(if synthetic && on_cpu { 16 } else { 32 });
            let scen = data
                .scenarios
                .or(synthetic.then_some(if on_cpu { 192 } else { 512 }));
            let train_src = source(&data.data, &data.maps, scen, data.seed)?;
            if config.is_none() {
                // Without a config file the horizons follow the data (AV2: 50 observed / 60 predicted).
                let (o, p) = train_src.horizons();
                cfg.model.obs_steps = o;
                cfg.model.pred_steps = p;
            }
            let train_set = load(&train_src, limit, &cfg)?;
            let val_spec = val.or_else(|| synthetic.then(|| "synthetic".to_string()));
            let val_set = match val_spec {
                Some(v) => {
                    // A held-out synthetic world: another seed than training's.
                    let vs = source(
                        &v,
                        &data.maps,
                        Some(if on_cpu { 64 } else { 128 }),
                        data.seed.wrapping_add(1_000_003),
                    )?;
                    Some(load(&vs, None, &cfg)?)
                }
                None => None,
            };
            let opts = TrainOptions {
                epochs,
                batch_size: bs,
                seed: data.seed,
                out: out.clone(),
                resume,
                init,
                log_every,
                checkpoint_every,
                nan_policy: on_nan,
                max_skipped,
                progress: true,
                max_steps: None,
            };
            let summary = match gpu {
                Some(mut g) => train_on(&mut g, &cfg, &opts, &train_set, val_set.as_deref())?,
                None => train_on(
                    &mut CpuBackend::<f32>::new(),
                    &cfg,
                    &opts,
                    &train_set,
                    val_set.as_deref(),
                )?,
            };
            eprintln!(
                "done: {} steps, loss {:.4} -> {:.4}, {} batches skipped; run directory {}",
                summary.steps,
                summary.first_loss.unwrap_or(f64::NAN),
                summary.last_loss.unwrap_or(f64::NAN),
                summary.skipped_batches,
                out.display()
            );
            Ok(())
        }
        Cmd::Preprocess {
            data,
            out,
            shard_size,
        } => {
            let cfg = Config::default();
            let src = source(&data.data, &data.maps, data.scenarios, data.seed)?;
            let t = std::time::Instant::now();
            let threads = rayon::current_num_threads();
            let sum = lanegcn::data::cache::build_cache(
                &src,
                &out,
                shard_size,
                &LoadOptions {
                    limit: None,
                    num_scales: Some(cfg.model.num_scales),
                },
            )?;
            let secs = t.elapsed().as_secs_f64();
            eprintln!("{}", sum.skipped);
            println!(
                "preprocessed {} scenarios into {} shards in {:.2} s: {:.0} sequences/s ({:.0} per core, {threads} threads) -> {}",
                sum.scenarios,
                sum.shards.len(),
                secs,
                sum.scenarios as f64 / secs,
                sum.scenarios as f64 / secs / threads as f64,
                out.display()
            );
            Ok(())
        }
        Cmd::Synth {
            out,
            scenarios,
            seed,
        } => {
            let world = lanegcn::data::synthetic::SyntheticWorld::new(
                &lanegcn::data::synthetic::SyntheticConfig::default(),
                seed,
            );
            let idx: Vec<u64> = (0..scenarios as u64).collect();
            let files = lanegcn::data::synthetic::write_av1(&out, &world, &idx)?;
            println!(
                "wrote {} files to {} (read back with --data av1:{})",
                files.len(),
                out.display(),
                out.display()
            );
            Ok(())
        }
        Cmd::Bench {
            device,
            adapter,
            batch_size,
            steps,
            fixture,
            json,
        } => {
            let opt = lanegcn::bench::BenchOptions {
                batch_size,
                steps,
                fixture,
            };
            let r = with_backend!(device, adapter.as_deref(), |be| lanegcn::bench::bench(
                be, &opt
            ))?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                print!("{}", r.table());
            }
            Ok(())
        }
        Cmd::Predict {
            checkpoint,
            data,
            device,
            adapter,
            batch_size,
            limit,
            out,
        } => {
            let ck = lanegcn::checkpoint::Checkpoint::load(&checkpoint, &Config::default())?;
            let cfg = ck.config.clone();
            // A bare `synthetic` predicts 100 scenarios; `synthetic:N` keeps its N.
            let src = source(
                &data.data,
                &data.maps,
                data.scenarios.or((data.data == "synthetic").then_some(100)),
                data.seed,
            )?;
            let set = load(&src, limit, &cfg)?;
            let preds = with_backend!(device, adapter.as_deref(), |be| {
                lanegcn::predict::predict_with_params(be, &cfg, &ck.params, &set, batch_size)
            })?;
            let av2 = set.iter().all(|s| s.obs_steps == 50);
            let kind = lanegcn::predict::write_predictions(&out, &cfg, &preds, av2)?;
            println!(
                "wrote {} predictions ({} modes x {} steps, world frame) for {} scenarios to {} ({})",
                preds.len(),
                cfg.model.num_modes,
                cfg.model.pred_steps,
                set.len(),
                out.display(),
                if kind == lanegcn::predict::OutputKind::Av2Parquet { "AV2 submission parquet" } else { "JSON" }
            );
            Ok(())
        }
        Cmd::Plot {
            checkpoint,
            data,
            scenario,
            device,
            adapter,
            out,
        } => {
            let ck = checkpoint
                .as_ref()
                .map(|c| lanegcn::checkpoint::Checkpoint::load(c, &Config::default()))
                .transpose()?;
            let cfg = ck.as_ref().map(|c| c.config.clone()).unwrap_or_default();
            let src = source(&data.data, &data.maps, data.scenarios, data.seed)?;
            let sc = lanegcn::plot::find_scenario(
                &src,
                &LoadOptions {
                    limit: None,
                    num_scales: Some(cfg.model.num_scales),
                },
                &scenario,
            )?;
            let pred = match &ck {
                Some(ck) => {
                    let one = std::slice::from_ref(&sc);
                    let p = with_backend!(device, adapter.as_deref(), |be| {
                        lanegcn::predict::predict_with_params(be, &cfg, &ck.params, one, 1)
                    })?;
                    p.into_iter().next()
                }
                None => None,
            };
            let scene = lanegcn::plot::scene(&sc, pred.as_ref());
            lanegcn::plot::plot_scene(&scene, &out)?;
            println!(
                "plotted scenario {} ({} actors, {} lane nodes, {} modes) to {}",
                sc.id,
                sc.num_actors,
                sc.graph.num_nodes,
                scene.modes.len(),
                out.display()
            );
            Ok(())
        }
        Cmd::PlotRun { run_dir, out } => {
            let rc = lanegcn::plot::plot_run(&run_dir, &out)?;
            println!(
                "plotted {} train and {} val points to {}",
                rc.train.len(),
                rc.val.len(),
                out.display()
            );
            Ok(())
        }
        Cmd::Eval {
            checkpoint,
            data,
            device,
            adapter,
            batch_size,
            limit,
            json,
        } => {
            let ck = lanegcn::checkpoint::Checkpoint::load(&checkpoint, &Config::default())?;
            let cfg = ck.config.clone();
            let src = source(
                &data.data,
                &data.maps,
                data.scenarios.or(Some(512)),
                data.seed,
            )?;
            let set = load(&src, limit, &cfg)?;
            let report = with_backend!(device, adapter.as_deref(), |be| {
                lanegcn::eval::evaluate(be, &cfg, &ck.params, &set, batch_size)
            });
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                print!("{}", report.table());
            }
            Ok(())
        }
    }
}

fn train_on<B: Backend>(
    be: &mut B,
    cfg: &Config,
    opts: &TrainOptions,
    train: &[Scenario],
    val: Option<&[Scenario]>,
) -> Result<lanegcn::train::TrainSummary> {
    eprintln!("backend: {}", be.name());
    lanegcn::train::train(be, cfg, opts, train, val)
}

/// Open the GPU backend on the adapter named by `--adapter` / WGPU_ADAPTER_NAME or the best one.
fn open_gpu(adapter: Option<&str>) -> Result<GpuBackend> {
    let g = GpuBackend::with_adapter(adapter)?;
    let c = g.context();
    eprintln!(
        "adapter: {} ({:?}, {:?}){}",
        c.info.name,
        c.info.backend,
        c.info.device_type,
        if c.is_software {
            " — software adapter"
        } else {
            ""
        }
    );
    Ok(g)
}

fn print_adapters() {
    let list = lanegcn::backend::gpu::list_adapters();
    if list.is_empty() {
        println!("adapters: none found (install a Vulkan/Metal/DX12 driver; Mesa lavapipe for a software one)");
    }
    for a in list {
        println!(
            "adapter: {} | {} | {}{} | max storage binding {} MiB | workgroup memory {} KiB | {} invocations/workgroup | timestamps {}",
            a.name,
            a.backend,
            a.device_type,
            if a.is_software { " (software)" } else { "" },
            a.max_storage_buffer_binding_size >> 20,
            a.max_compute_workgroup_storage_size >> 10,
            a.max_compute_invocations_per_workgroup,
            if a.timestamp_query { "yes" } else { "no" }
        );
    }
}
