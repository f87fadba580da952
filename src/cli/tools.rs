//! The other commands: `info`, `reference-check`, `bench`, `preprocess` and `synth`.

use super::count;
use super::data::{load_config, load_options, DataArgs};
use super::device::{open_device, print_adapters, with_backend, DeviceArgs};
use anyhow::{bail, Result};
use lanegcn::data::source::DataSource;
use lanegcn::diagnostics::reference_check;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    /// Model config (TOML or JSON) whose parameters are counted (default: the paper's model).
    #[arg(long, value_name = "FILE", conflicts_with = "checkpoint")]
    config: Option<PathBuf>,
    /// Describe this checkpoint instead: format, model config, progress, best validation and
    /// parameter count (from its header; the tensors are not read).
    #[arg(long, value_name = "FILE")]
    checkpoint: Option<PathBuf>,
    /// Also estimate the GPU memory of a training step at this batch size: parameters with
    /// gradients and Adam state, the peak of live tensors and the pool's expected peak.
    #[arg(long, value_name = "N", value_parser = super::data::parse_batch_size)]
    batch_size: Option<usize>,
    /// Describe this source (av1:DIR, av2:DIR, cache:DIR, synthetic[:N]): its kind, inputs
    /// and steps; with --batch-size, size the memory estimate from its first scenes instead
    /// of AV1-sized synthetic ones.
    #[arg(long, value_name = "SOURCE")]
    data: Option<String>,
    /// Map folder for --data av1:DIR (default: map_files/ next to DIR or its parent).
    #[arg(long, value_name = "DIR", requires = "data")]
    maps: Option<PathBuf>,
    /// With --batch-size: the GPU memory to fit (e.g. 6G; default: LANEGCN_GPU_MEMORY if
    /// set): prints the largest batch size expected to fit it.
    #[arg(long, value_name = "BYTES", requires = "batch_size", value_parser = super::device::parse_memory)]
    memory: Option<u64>,
}

impl InfoArgs {
    pub fn run(self) -> Result<()> {
        let cfg = match &self.checkpoint {
            Some(c) => describe_checkpoint(c)?,
            None => load_config(self.config.as_ref())?,
        };
        let ps = lanegcn::model::ParamSet::zeros(&cfg.model);
        println!("parameters: {}", ps.num_elements());
        for (m, c) in ps.module_counts() {
            println!("  {m:<10} {c:>9}");
        }
        println!("parameter tensors: {}", ps.len());
        print_adapters();
        if let Some(spec) = &self.data {
            describe_data(&super::data::source(spec, &self.maps, None, 0)?)?;
        }
        if let Some(bs) = self.batch_size {
            self.memory_estimate(&cfg, bs)?;
        }
        Ok(())
    }

    /// `--batch-size`: the step's memory on the shape-only backend (`lanegcn::diagnostics::memory`).
    fn memory_estimate(&self, cfg: &lanegcn::config::Config, bs: usize) -> Result<()> {
        use lanegcn::diagnostics::memory::{estimate, representative_batch, DeviceLimits};
        let budget = self
            .memory
            .or_else(lanegcn::backend::gpu::memory_budget_from_env);
        // The best adapter's limits, else a typical desktop GPU's.
        let mut lim = DeviceLimits::default();
        let on = match lanegcn::backend::gpu::list_adapters().first() {
            Some(a) => {
                lim.max_binding = a.max_storage_buffer_binding_size;
                lim.max_buffer = a.max_buffer_size;
                format!("the limits of adapter 0 ({})", a.name)
            }
            None => "2 GiB buffers (no adapter found)".to_string(),
        };
        let scenes = match &self.data {
            Some(spec) => {
                let src = super::data::source(spec, &self.maps, None, 0)?;
                let (sc, _) = super::data::load_report(&src, Some(bs), cfg)?;
                if sc.len() < bs {
                    bail!(
                        "data {src}: only {} loaded, fewer than --batch-size {bs}",
                        count(sc.len(), "scene", "scenes")
                    );
                }
                Some((sc, src))
            }
            None => None,
        };
        // The first n scenes of --data, else n representative ones.
        let batch_of = |n: usize| match &scenes {
            Some((sc, _)) => {
                let refs: Vec<_> = sc[..n].iter().collect();
                lanegcn::data::batch::Batch::new(&refs, &cfg.model)
            }
            None => representative_batch(&cfg.model, n),
        };
        let what = match &scenes {
            Some((_, src)) => format!("the first {bs} scenes of {src}"),
            None => "AV1-sized synthetic scenes (30 actors, 55 lanes of 21 nodes each, as bench)"
                .to_string(),
        };
        let batch = batch_of(bs);
        let e = estimate(&cfg.model, &cfg.loss, &batch, lim);
        let mib = |b: u64| b as f64 / (1u64 << 20) as f64;
        let s = e.shape;
        println!("GPU memory of a training step at batch {bs}, estimated from {what}, with {on}:");
        println!(
            "  batch: {} actors, {} lane nodes, attention pairs a2m {} m2a {} a2a {}",
            s.actors, s.nodes, s.a2m, s.m2a, s.a2a
        );
        println!(
            "  parameters, gradients and Adam state: {:.1} MiB",
            mib(e.params_grads_adam)
        );
        println!("  live tensors at their peak: {:.1} MiB", mib(e.live_peak));
        println!(
            "  expected pool peak: {:.1} MiB (size classes and reused free buffers: {:+.0}%)",
            mib(e.pool_peak),
            (e.pool_peak as f64 / e.live_peak.max(1) as f64 - 1.0) * 100.0
        );
        if let Some(b) = budget {
            // Memory grows about linearly with the batch: the slope from half this batch.
            let half = (bs / 2).max(1);
            let small = (half < bs)
                .then(|| estimate(&cfg.model, &cfg.loss, &batch_of(half), lim).pool_peak);
            let fits = match small {
                Some(p1) if half < bs && e.pool_peak > p1 => {
                    let slope = (e.pool_peak - p1) as f64 / (bs - half) as f64;
                    let fixed = p1 as f64 - slope * half as f64;
                    ((b as f64 - fixed) / slope).floor().max(0.0) as usize
                }
                _ => (b as f64 / e.pool_peak.max(1) as f64 * bs as f64).floor() as usize,
            };
            println!(
                "  within {:.1} MiB: a batch of about {fits} such scenes fits{}",
                mib(b),
                if fits < bs {
                    " (lower --batch-size)"
                } else {
                    ""
                }
            );
        }
        Ok(())
    }
}

#[derive(clap::Args, Debug)]
pub struct ReferenceCheckArgs {
    /// The official LaneGCN fixture folder (e.g. ../shared/fixtures/official_lanegcn).
    #[arg(long, value_name = "DIR")]
    fixture: PathBuf,
    /// The AV1 CSV folder holding the fixture's sequences, as av1:DIR (checks preprocessing too).
    #[arg(long, value_name = "SOURCE")]
    data: Option<String>,
    /// Map folder for --data (default: map_files/ next to DIR or its parent).
    #[arg(long, value_name = "DIR", requires = "data")]
    maps: Option<PathBuf>,
    #[command(flatten)]
    device: DeviceArgs,
    /// f32: the chosen backend, judged against the fixture's float64 companion by the
    /// reference's own float32 deviation. f64: the CPU backend in float64, which must agree
    /// with the companion to float64 rounding (a proof of every op's arithmetic).
    #[arg(long, default_value = "f32")]
    precision: reference_check::Precision,
    /// Print one JSON object (notes, items, pass) instead of the table.
    #[arg(long)]
    json: bool,
}

impl ReferenceCheckArgs {
    pub fn run(self) -> Result<()> {
        let sc = lanegcn::data::fixture::load_fixture_scenarios(&self.fixture)?;
        let mut items = Vec::new();
        if let Some(d) = &self.data {
            let DataSource::Av1 { dir, .. } = d.parse::<DataSource>()? else {
                bail!("--data must be av1:CSV_DIR for reference-check");
            };
            items.extend(
                lanegcn::diagnostics::reference_preprocess::check_preprocessing(
                    &self.fixture,
                    &dir,
                    self.maps.as_deref(),
                )?,
            );
        }
        let opts = reference_check::Options {
            precision: self.precision,
        };
        let fixture = &self.fixture;
        let mut report = if self.precision == reference_check::Precision::F64 {
            // The float64 CPU backend is the subject: no device is chosen.
            if self.device.adapter.is_some() {
                bail!("--precision f64 runs on the float64 CPU backend only: drop --adapter");
            }
            let mut be = lanegcn::backend::cpu::CpuBackend::<f64>::new();
            lanegcn::run::guard::guarded(|| reference_check::run(&mut be, fixture, &sc, &opts))
                .map_err(anyhow::Error::msg)??
        } else {
            let mut dev = open_device(&self.device)?;
            with_backend!(&mut dev, |be| reference_check::run(be, fixture, &sc, &opts))?
        };
        report.items.splice(0..0, items);
        let ok = if self.json {
            let pass = report.items.iter().all(|i| i.info || i.pass);
            println!(
                "{}",
                serde_json::json!({"notes": report.notes, "items": report.items, "pass": pass})
            );
            pass
        } else {
            reference_check::print_report(&report)
        };
        if !ok {
            std::process::exit(2);
        }
        Ok(())
    }
}

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    #[command(flatten)]
    device: DeviceArgs,
    /// Scenarios per timed step (with --data: per prepared batch).
    #[arg(long, value_name = "N", default_value_t = 4, value_parser = super::data::parse_batch_size)]
    batch_size: usize,
    /// Timed steps after the warm-up (3 to 8 steps, until a step creates no GPU bind group;
    /// the figures are medians), at least 1.
    #[arg(long, value_name = "N", default_value_t = 5, value_parser = super::data::parse_positive)]
    steps: usize,
    /// Time the official fixture's 4-scenario batch with its weights instead of synthetic
    /// AV1-sized scenarios (e.g. ../shared/fixtures/official_lanegcn).
    #[arg(long, value_name = "DIR")]
    fixture: Option<PathBuf>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// Measure the data pipeline instead of the model: the scenarios/s it prepares training
    /// batches from this source (e.g. cache:DIR) and the peak resident set. No device is used.
    #[arg(long, value_name = "SOURCE")]
    data: Option<String>,
    /// With --data: threads preparing batches (0: inline).
    #[arg(long, value_name = "N", default_value_t = lanegcn::data::pipeline::PipelineOptions::default().workers, requires = "data")]
    data_workers: usize,
    /// With --data: prepare at most this many batches, at least 1 (default: one epoch).
    #[arg(long, value_name = "N", requires = "data", value_parser = super::data::parse_positive)]
    batches: Option<usize>,
    /// With --data: the model config the batches are built for (TOML or JSON; default: the
    /// paper's).
    #[arg(long, value_name = "FILE", requires = "data")]
    config: Option<PathBuf>,
}

impl BenchArgs {
    pub fn run(self) -> Result<()> {
        if let Some(spec) = &self.data {
            let cfg = load_config(self.config.as_ref())?;
            let src = super::data::source(spec, &None, None, 0)?;
            let set = super::data::open_set(&src, None, &cfg)?;
            let pipe = lanegcn::data::pipeline::PipelineOptions {
                workers: self.data_workers,
                ..Default::default()
            };
            let r = lanegcn::diagnostics::bench::bench_data(
                &*set,
                &cfg,
                self.batch_size,
                &pipe,
                self.batches,
            )?;
            if self.json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                print!("{}", r.table());
            }
            return Ok(());
        }
        let opt = lanegcn::diagnostics::bench::BenchOptions {
            batch_size: self.batch_size,
            steps: self.steps,
            fixture: self.fixture,
        };
        let mut dev = open_device(&self.device)?;
        let r = with_backend!(&mut dev, |be| lanegcn::diagnostics::bench::bench(be, &opt))?;
        if self.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            print!("{}", r.table());
        }
        Ok(())
    }
}

#[derive(clap::Args, Debug)]
pub struct PreprocessArgs {
    #[command(flatten)]
    data: DataArgs,
    /// Cache folder to write (shards and manifest.json); read back with --data cache:DIR.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Scenarios per shard, at least 1.
    #[arg(long, value_name = "N", default_value_t = 1024, value_parser = super::data::parse_positive)]
    shard_size: usize,
    /// Model config (TOML or JSON) whose number of scales the lane graphs are built with
    /// (default: the paper's 6).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Replace a cache already in --out (its shards and manifest are removed first).
    #[arg(long)]
    replace: bool,
}

impl PreprocessArgs {
    pub fn run(self) -> Result<()> {
        let src = self.data.source()?;
        let t = std::time::Instant::now();
        let threads = rayon::current_num_threads();
        let sum = lanegcn::data::source::build_cache(
            &src,
            &self.out,
            self.shard_size,
            &load_options(&load_config(self.config.as_ref())?),
            self.replace,
        )?;
        let secs = t.elapsed().as_secs_f64();
        eprintln!("{}", sum.skipped);
        println!(
            "preprocessed {} into {} in {:.2} s: {:.0} sequences/s ({:.0} per core, {threads} threads) -> {}",
            count(sum.scenarios, "scenario", "scenarios"),
            count(sum.shards.len(), "shard", "shards"),
            secs,
            sum.scenarios as f64 / secs,
            sum.scenarios as f64 / secs / threads as f64,
            self.out.display()
        );
        Ok(())
    }
}

#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    /// Folder to write (CSVs in it, city XML maps in a map_files/ folder next to it).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Number of scenarios (one CSV each), at least 1.
    #[arg(long, value_name = "N", default_value_t = 100, value_parser = super::data::parse_positive)]
    scenarios: usize,
    /// Seed of the synthetic world.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

impl SynthArgs {
    pub fn run(self) -> Result<()> {
        use lanegcn::data::synthetic::{write_av1, SyntheticConfig, SyntheticWorld};
        let world = SyntheticWorld::new(&SyntheticConfig::default(), self.seed);
        let idx: Vec<u64> = (0..self.scenarios as u64).collect();
        let files = write_av1(&self.out, &world, &idx)?;
        println!(
            "wrote {} to {} (read back with --data av1:{})",
            count(files.len(), "file", "files"),
            self.out.display(),
            self.out.display()
        );
        Ok(())
    }
}

/// `info --checkpoint`: what the file's header says (nothing else of it is read); returns the
/// model config whose parameters `info` then counts.
fn describe_checkpoint(path: &std::path::Path) -> Result<lanegcn::config::Config> {
    let h = lanegcn::model::checkpoint::read_header(path)?;
    let kind = match (&h.config, h.has_adam()) {
        (Some(_), true) => "checkpoint of a training run (parameters, Adam state, progress)",
        (Some(_), false) => "checkpoint (parameters and config, no Adam state)",
        (None, _) => "plain weights file (no config or progress: safetensors without this project's metadata, or a PyTorch file)",
    };
    println!("checkpoint {}: {kind}", path.display());
    println!(
        "  format: {}; {}, {:.1} MiB",
        h.format.as_deref().unwrap_or("none"),
        count(h.tensors.len(), "tensor", "tensors"),
        h.file_len as f64 / (1u64 << 20) as f64
    );
    println!("  parameters in the file: {}", h.num_parameters());
    let cfg = match &h.config {
        Some(c) => c.clone(),
        None => {
            println!("  config: none stored (the default, paper, config is assumed below)");
            lanegcn::config::Config::default()
        }
    };
    let (m, o) = (&cfg.model, &cfg.optim);
    println!(
        "  model: {} channels, actor widths {:?}, {}, {}, {}, {}, {} observed / {} predicted steps",
        m.channels,
        m.actor_widths,
        count(m.num_scales, "scale", "scales"),
        count(m.num_lane_blocks, "lane block", "lane blocks"),
        count(m.num_att_blocks, "attention block", "attention blocks"),
        count(m.num_modes, "mode", "modes"),
        m.obs_steps,
        m.pred_steps
    );
    println!(
        "  schedule: {:?}, lr {:?} at epochs {:?}; rotation augmentation {} degrees",
        o.schedule, o.lr, o.lr_epochs, cfg.augment.rot_deg
    );
    if let Some(misfit) = h.misfit(m) {
        println!("  warning: the tensors do not fit this config: {misfit}");
    }
    match &h.progress {
        Some(p) => {
            println!(
                "  progress: {} taken; next: epoch {}, batch {} (seed {}, batch size {}, {}); {} skipped",
                count(p.step as usize, "step", "steps"),
                p.epoch + 1,
                p.batch,
                p.seed,
                p.batch_size.map_or("not recorded".to_string(), |b| b.to_string()),
                count(p.ranks, "rank", "ranks"),
                count(p.skipped_batches, "batch", "batches")
            );
            match p.best_fde6 {
                Some(b) => println!("  best validation minFDE6: {b:.4}"),
                None => println!("  best validation minFDE6: none recorded"),
            }
        }
        None => println!("  progress: none stored"),
    }
    Ok(cfg)
}

/// `info --data`: the source's kind, inputs and steps, from its file list or manifest (no
/// scenario is read).
fn describe_data(src: &DataSource) -> Result<()> {
    use lanegcn::data::cache::Manifest;
    let steps = lanegcn::eval::forward::source_horizons(src)?;
    let what = match src {
        DataSource::Cache { dir } => match Manifest::read(dir)? {
            Some(m) => format!(
                "a cache of {} in {}, built from {} data with {} scales",
                count(m.scenarios(), "scenario", "scenarios"),
                count(m.shards.len(), "shard", "shards"),
                m.config.source,
                m.config.num_scales
            ),
            None => "a cache without a manifest (an older build)".to_string(),
        },
        DataSource::Synthetic { n, .. } => {
            format!(
                "the synthetic world, {}",
                count(*n, "scenario", "scenarios")
            )
        }
        _ => {
            let l = src.loader(&load_options(&lanegcn::config::Config::default()))?;
            format!(
                "raw {} data, {}",
                if matches!(src, DataSource::Av2 { .. }) {
                    "Argoverse 2"
                } else {
                    "Argoverse 1"
                },
                count(l.items().len(), "input", "inputs")
            )
        }
    };
    println!("data {src}: {what}");
    if let Some((o, p)) = steps {
        println!("  {o} observed / {p} predicted steps per scenario");
    }
    Ok(())
}
