use std::process::ExitCode;

use clap::{Parser, Subcommand};

use rocp_gpu::bench;

/// Recurrent off-policy RL (RDPG, RTD3, RSAC, RSAC-Share; DDPG, TD3, SAC) for memory-based
/// continuous control, with WGSL compute kernels on any GPU and a native CPU backend.
#[derive(Parser)]
#[command(name = "rocp-gpu", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train an agent (the paper's defaults for the algorithm and environment unless a config
    /// file or --set says otherwise). Writes config.toml, metrics.mcap and checkpoints to
    /// --out. Ctrl-C or SIGTERM finishes the step, checkpoints and exits with status 75 (a
    /// second signal exits at once); a diverged seed makes the exit status 1.
    Train {
        /// ddpg, td3, sac, rdpg, rtd3, rsac, rsac-share
        #[arg(long)]
        algo: Option<String>,
        /// environment id (see `rocp-gpu envs`)
        #[arg(long)]
        env: Option<String>,
        /// TOML file with any of the config keys (README lists them)
        #[arg(long)]
        config: Option<std::path::PathBuf>,
        /// total environment steps
        #[arg(long)]
        steps: Option<u64>,
        #[arg(long, conflicts_with = "seeds")]
        seed: Option<u64>,
        /// several seeds in one process, every network of every seed batched: 0-4, 0,3,7
        /// (one run directory per seed: OUT/seed-N)
        #[arg(long, value_name = "LIST")]
        seeds: Option<String>,
        /// auto, gpu, cpu or software
        #[arg(long)]
        device: Option<String>,
        /// run directory (default runs/ENV/ALGO/seed-N; with --seeds the folder of the seed
        /// directories, default runs/ENV/ALGO)
        #[arg(long)]
        out: Option<std::path::PathBuf>,
        /// override a config key: --set key=value (repeatable)
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// continue the run in this directory from its newest valid checkpoint (its
        /// config.toml decides everything; other options are not allowed). A seed folder of a
        /// --seeds run, or the folder holding them, resumes all of its seeds together
        #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["algo", "env", "config", "steps", "seed", "seeds", "out", "sets"])]
        resume: Option<std::path::PathBuf>,
    },
    /// Run the deterministic actor of a run's newest valid checkpoint; optionally record every
    /// step (observation, action, reward, done flags, env state, summarizer h and c) as MCAP.
    Eval {
        /// the run directory (holds config.toml and checkpoints/)
        #[arg(long, value_name = "RUN_DIR")]
        checkpoint: std::path::PathBuf,
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// write every step to this MCAP file (format: src/train/eval.rs)
        #[arg(long)]
        record: Option<std::path::PathBuf>,
        /// keep every episode's return, length and success in RUN_DIR/final-eval.json, which
        /// `report` tabulates ("The final actor"); e.g. --episodes 100 --save once a run is done
        #[arg(long)]
        save: bool,
        #[arg(long, default_value = "auto")]
        device: String,
    },
    /// The paper's figures and tables from run directories: learning curves, success rates,
    /// training statistics, cost, return tables (Markdown, CSV), trajectory and memory pictures
    /// from evaluation recordings, and an index.html showing them all.
    Report {
        /// Run directories, folders holding many runs (searched recursively), metrics.mcap
        /// files, or glob patterns ("runs/pendulum-p/*/seed-*")
        #[arg(required = true, value_name = "RUN_DIR")]
        runs: Vec<String>,
        /// Output folder (created)
        #[arg(long)]
        out: std::path::PathBuf,
        /// Step budgets of the returns-at-budget table (default: quarters of each env's budget)
        #[arg(long, value_delimiter = ',')]
        budgets: Vec<u64>,
        /// Summarizer layer of the memory pictures (default: the last)
        #[arg(long)]
        memory_layer: Option<usize>,
        /// Episodes drawn per evaluation recording (push-r-bump: one per case)
        #[arg(long, default_value_t = 3)]
        episodes: usize,
    },
    /// Where every run below the given folders stands: running (a process holds its run.lock),
    /// done, stopped (resumable), diverged; the step it reached, its last and best evaluation,
    /// its speed and, while it runs, the time left.
    Status {
        /// Run directories, folders holding runs (searched recursively), or glob patterns
        #[arg(required = true, value_name = "RUN_DIR")]
        runs: Vec<String>,
        /// print JSON (every run's details) instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Sweeps: plan (algorithms x environments x seeds) into a folder, then run the tasks here
    /// (--local N) or as a Slurm job array (--slurm); `sweep run DIR --task N` runs one task,
    /// resumably; `sweep status DIR` shows progress.
    Sweep(Box<rocp_gpu::sweep::cli::SweepArgs>),
    /// Export a run's metrics (metrics.mcap) as one CSV per channel, for pandas users.
    Export {
        #[command(subcommand)]
        what: ExportWhat,
    },
    /// List every GPU adapter (backend, type, driver, limits, features) and the device `auto` picks.
    Info,
    /// List the environments (id, observation and action sizes, episode length, description),
    /// or draw an episode of one.
    Envs {
        #[command(subcommand)]
        what: Option<EnvsWhat>,
    },
    /// Benchmarks: medians of repeated runs, every available backend in one process.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
}

#[derive(Subcommand)]
enum ExportWhat {
    /// RUN_DIR/metrics.mcap -> RUN_DIR/{train_episode,eval,update,perf}.csv (give RUN_DIR or
    /// its metrics.mcap)
    Csv { run_dir: std::path::PathBuf },
}

#[derive(Subcommand)]
enum EnvsWhat {
    /// Draw one episode as a picture (.svg or .png): watermaze arena and path, push-r-bump finger
    /// track and bumps, pendulum/cartpole angle and position over time, reacher arm and goal.
    Render {
        /// Environment id (see `rocp-gpu envs`).
        #[arg(long)]
        env: String,
        /// `random` (uniform actions) or `scripted` (a hand-written controller that solves the task).
        #[arg(long, default_value = "scripted")]
        policy: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output file; the extension (.svg or .png) picks the format.
        #[arg(long)]
        out: std::path::PathBuf,
    },
}

#[derive(Subcommand)]
enum BenchWhat {
    /// One recurrent summarizer unroll at the paper's size (B=10, T=201, 2x256), forward only
    /// and forward+BPTT, M = 1, 2 and 5 modules, on the CPU backend and every adapter, with PyTorch's
    /// LSTM timed alongside when a Python with torch is found.
    Rnn {
        #[arg(long, default_value_t = 5)]
        samples: usize,
        /// Cell types to time (lstm, gru, vrnn).
        #[arg(long, value_delimiter = ',', default_value = "lstm")]
        cells: Vec<String>,
        /// Only the CPU backend.
        #[arg(long)]
        cpu_only: bool,
        /// Module counts M to time.
        #[arg(long, value_delimiter = ',', default_value = "1,2,5")]
        modules: Vec<usize>,
        /// CPU backend thread counts to time (default: 1 and every core).
        #[arg(long, value_delimiter = ',')]
        threads: Vec<usize>,
        /// Python with torch to time PyTorch with, side by side (default: python3 if it imports torch).
        #[arg(long, value_name = "PYTHON")]
        torch: Option<String>,
        /// Do not time PyTorch.
        #[arg(long)]
        no_torch: bool,
    },
    /// One gradient update of every agent at the paper's size (T=200 and, for RSAC, T=50), on
    /// the CPU backend and every hardware adapter, with PyTorch timed alongside when a Python with torch is found.
    Update {
        #[arg(long, default_value_t = 3)]
        samples: usize,
        /// Algorithms to time (default: all seven).
        #[arg(long, value_delimiter = ',')]
        algos: Vec<String>,
        /// Also time software adapters (lavapipe: minutes per agent at this size).
        #[arg(long)]
        software: bool,
        /// Skip the CPU backend.
        #[arg(long)]
        no_cpu: bool,
        /// Also time N seeds batched in one agent against one seed (side by side)
        #[arg(long, default_value_t = 1)]
        seeds: usize,
        /// Network sizes: paper (LSTM 2x256, MLPs 256x256), small (the CI learning test's: LSTM 1x32, MLPs 64x64) or fidelity (configs/fidelity: LSTM 1x64, MLPs 128x128)
        #[arg(long, default_value = "paper")]
        size: String,
        /// CPU backend thread counts to time (default: 1 and every core).
        #[arg(long, value_delimiter = ',')]
        threads: Vec<usize>,
        /// Python with torch to time PyTorch with, side by side (default: python3 if it imports torch).
        #[arg(long, value_name = "PYTHON")]
        torch: Option<String>,
        /// Do not time PyTorch.
        #[arg(long)]
        no_torch: bool,
        /// Episode lengths T to time the recurrent agents at (default: 200, and 50 for RSAC).
        #[arg(long, value_delimiter = ',')]
        lengths: Vec<usize>,
    },
    /// Acting: one action of the paper's RSAC and SAC actors and one refresh of the acting copy,
    /// training on each backend, with the actor there or on the CPU (what `acting_device = auto`
    /// is based on).
    Act {
        #[arg(long, default_value_t = 5)]
        samples: usize,
    },
    /// Single-thread environment steps per second, every environment (random actions).
    Envs {
        /// Seconds of stepping per environment and repeat.
        #[arg(long, default_value_t = 0.5)]
        seconds: f64,
    },
    /// GEMM at the shapes training uses (10x512x1024, 2000x512x1024, 1024^3, 5 modules) on the
    /// CPU backend and every wgpu adapter; GFLOP/s and the ratio to the CPU backend. Then the CPU's
    /// recurrent step product (10x256x1024) in the weight layouts and kernels it had and has.
    Kernels {
        /// Timed samples per case (the median is reported).
        #[arg(long, default_value_t = 5)]
        samples: usize,
        /// Also time the workgroup-memory GEMM kernel on software adapters (slow there).
        #[arg(long)]
        all_kernels: bool,
    },
}

/// The exit status of a clean stop by a signal (EX_TEMPFAIL: resumable).
const EXIT_STOPPED: u8 = 75;

#[allow(clippy::too_many_arguments)]
fn train(
    algo: Option<String>,
    env: Option<String>,
    config: Option<std::path::PathBuf>,
    steps: Option<u64>,
    seed: Option<u64>,
    seeds: Option<String>,
    device: Option<String>,
    out: Option<std::path::PathBuf>,
    mut sets: Vec<String>,
) -> anyhow::Result<ExitCode> {
    for (k, v) in [
        ("steps", steps.map(|v| v.to_string())),
        ("seed", seed.map(|v| v.to_string())),
        ("seeds", seeds.map(|v| format!("\"{v}\""))),
        ("device", device.map(|d| format!("\"{d}\""))),
    ] {
        if let Some(v) = v {
            sets.push(format!("{k}={v}"));
        }
    }
    let cfg = rocp_gpu::train::Config::resolve(algo.as_deref(), env.as_deref(), config.as_deref(), &sets)?;
    let (seeds, dirs) = match &cfg.seeds {
        Some(list) => {
            let parent = out.unwrap_or_else(|| std::path::PathBuf::from(format!("runs/{}/{}", cfg.env, cfg.algo)));
            let dirs = list.iter().map(|&s| parent.join(rocp_gpu::train::seed_dir_name(s))).collect();
            (list.clone(), dirs)
        }
        None => {
            let d = out.unwrap_or_else(|| {
                std::path::PathBuf::from(format!("runs/{}/{}/seed-{}", cfg.env, cfg.algo, cfg.seed))
            });
            (vec![cfg.seed], vec![d])
        }
    };
    // a fresh run never overwrites an existing one (every seed's folder is checked first)
    for d in &dirs {
        rocp_gpu::train::checkpoint::ensure_no_run(d)?;
    }
    let progress = progress();
    install_stop_handlers()?;
    let outcomes = on_device(
        &cfg.device,
        |be| rocp_gpu::train::train_seeds(be, &cfg, &seeds, Some(dirs.clone()), progress),
        |be| rocp_gpu::train::train_seeds(be, &cfg, &seeds, Some(dirs.clone()), progress),
    )?;
    Ok(report(&cfg, &outcomes))
}

/// A live bar in a terminal, a line per evaluation in a log.
fn progress() -> rocp_gpu::train::Progress {
    if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        rocp_gpu::train::Progress::Bar
    } else {
        rocp_gpu::train::Progress::Lines
    }
}

/// SIGINT/SIGTERM set the training loop's stop flag; a second one exits at once (status 1).
fn install_stop_handlers() -> anyhow::Result<()> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    for sig in [SIGINT, SIGTERM] {
        signal_hook::flag::register_conditional_shutdown(sig, 1, rocp_gpu::train::STOP.clone())?;
        signal_hook::flag::register(sig, rocp_gpu::train::STOP.clone())?;
    }
    Ok(())
}

/// Run `f` on the backend the device choice resolves to, printing it first.
fn on_device<T>(
    choice: &str,
    f_cpu: impl FnOnce(&rocp_gpu::backend::cpu::CpuBackend<f32>) -> anyhow::Result<T>,
    f_gpu: impl FnOnce(&rocp_gpu::backend::gpu::GpuBackend) -> anyhow::Result<T>,
) -> anyhow::Result<T> {
    use rocp_gpu::backend::{device as dev, Backend, DeviceChoice, DeviceKind};
    let choice: DeviceChoice = choice.parse()?;
    match dev::resolve(choice)? {
        DeviceKind::Cpu => {
            let be = rocp_gpu::backend::cpu::CpuBackend::<f32>::new();
            eprintln!("device: {}", be.describe());
            f_cpu(&be)
        }
        DeviceKind::Wgpu(adapter) => {
            let be = rocp_gpu::backend::gpu::GpuBackend::new(&adapter)?;
            eprintln!("device: {}", be.describe());
            f_gpu(&be)
        }
    }
}

fn resume(dir: &std::path::Path, device: Option<String>) -> anyhow::Result<ExitCode> {
    // a run folder, or the folder of a --seeds run's seed folders (any seed's config names the
    // device); anything else gets of_run's error
    let seed_folder = || {
        std::fs::read_dir(dir).ok()?.filter_map(|e| e.ok()).map(|e| e.path()).find(|p| p.join("config.toml").is_file())
    };
    let run =
        if dir.join("config.toml").exists() { dir.to_path_buf() } else { seed_folder().unwrap_or(dir.to_path_buf()) };
    let cfg = rocp_gpu::train::Config::of_run(&run)?;
    let progress = progress();
    let dev = device.unwrap_or(cfg.device.clone());
    install_stop_handlers()?;
    let outcomes = on_device(
        &dev,
        |be| rocp_gpu::train::resume(be, dir, progress),
        |be| rocp_gpu::train::resume(be, dir, progress),
    )?;
    Ok(report(&cfg, &outcomes))
}

/// One line per seed; the exit status: 75 after a signal, 1 when a seed diverged.
fn report(cfg: &rocp_gpu::train::Config, outcomes: &[rocp_gpu::train::Outcome]) -> ExitCode {
    use rocp_gpu::train::SeedStatus;
    let mut failed = Vec::new();
    let mut stopped = false;
    for o in outcomes {
        let dir = o.out_dir.as_ref().map(|d| d.display().to_string()).unwrap_or_default();
        match &o.status {
            SeedStatus::Diverged(msg, ckpt) => {
                let keep = ckpt.as_ref().map(|c| format!("; last good checkpoint {}", c.display())).unwrap_or_default();
                println!("{} on {} seed {}: FAILED: {msg}{keep}", cfg.algo, cfg.env, o.seed);
                failed.push(o.seed);
            }
            status => {
                stopped |= *status == SeedStatus::Stopped;
                if let Some(r) = o.records.last() {
                    println!(
                        "{} on {} seed {}: {} steps{}, final eval return {:.2} (min {:.2}, max {:.2}), {:.1} s; records in {dir}",
                        cfg.algo,
                        cfg.env,
                        o.seed,
                        r.step,
                        if stopped { " (stopped)" } else { "" },
                        r.eval_return_mean,
                        r.eval_return_min,
                        r.eval_return_max,
                        r.wall_s,
                    );
                }
                if let Some(e) = &o.final_eval {
                    let (min, max) =
                        e.returns.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
                    let ok = e.successes().map(|k| format!(", success rate {:.2}", k as f64 / e.returns.len() as f64));
                    println!(
                        "{} on {} seed {}: the final actor over {} episodes: mean return {:.2} (min {min:.2}, max {max:.2}){}; in {dir}/{}",
                        cfg.algo,
                        cfg.env,
                        o.seed,
                        e.returns.len(),
                        e.mean_return(),
                        ok.unwrap_or_default(),
                        rocp_gpu::train::eval::SAVED_EVAL_FILE
                    );
                }
            }
        }
    }
    if !failed.is_empty() {
        let list: Vec<String> = failed.iter().map(|s| s.to_string()).collect();
        eprintln!("error: {} of {} seeds diverged: {}", failed.len(), outcomes.len(), list.join(", "));
        ExitCode::FAILURE
    } else if stopped {
        ExitCode::from(EXIT_STOPPED)
    } else {
        ExitCode::SUCCESS
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Train { resume: Some(dir), device, .. } => return resume(&dir, device),
        Command::Train { algo, env, config, steps, seed, seeds, device, out, sets, resume: None } => {
            return train(algo, env, config, steps, seed, seeds, device, out, sets)
        }
        Command::Report { runs, out, budgets, memory_layer, episodes } => {
            let opts = rocp_gpu::report::Options {
                out: out.clone(),
                budgets: (!budgets.is_empty()).then_some(budgets),
                memory_layer,
                episodes,
            };
            let r = rocp_gpu::report::report(&runs, &opts)?;
            for w in &r.warnings {
                eprintln!("warning: {w}");
            }
            println!(
                "{} runs in {} experiments: {} files in {} (open {})",
                r.runs,
                r.experiments,
                r.files.len(),
                out.display(),
                out.join("index.html").display()
            );
        }
        Command::Sweep(args) => {
            // sweep run exits 75 when stopped by a signal (resumable: Slurm requeues it)
            let code = rocp_gpu::sweep::cli::run(*args)?;
            if code != 0 {
                use std::io::Write;
                let _ = std::io::stdout().flush();
                std::process::exit(code);
            }
        }
        Command::Status { runs, json } => {
            let mut warnings = Vec::new();
            let st = rocp_gpu::train::status::status(&runs, &mut warnings)?;
            for w in &warnings {
                eprintln!("warning: {w}");
            }
            if st.is_empty() {
                anyhow::bail!("no run found in {}", runs.join(" "));
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&st)?);
            } else {
                print!("{}", rocp_gpu::train::status::table(&st));
            }
        }
        Command::Export { what: ExportWhat::Csv { run_dir } } => {
            for p in rocp_gpu::metrics::export_csv(&run_dir)? {
                println!("{}", p.display());
            }
        }
        Command::Eval { checkpoint, episodes, seed, record, save, device } => {
            let f = |r: &rocp_gpu::train::eval::EvalSummary| {
                let n = r.returns.len().max(1) as f64;
                for (i, (ret, len)) in r.returns.iter().zip(&r.lengths).enumerate() {
                    let case = r.cases[i].map(|c| format!(", case {c}")).unwrap_or_default();
                    let ok = match r.success[i] {
                        Some(true) => ", success",
                        Some(false) => ", no success",
                        None => "",
                    };
                    println!("episode {i}: return {ret:.3}, {len} steps{case}{ok}");
                }
                println!("mean return {:.3} over {} episodes", r.returns.iter().sum::<f64>() / n, r.returns.len());
                if let Some(s) = r.successes {
                    let by_case: Vec<String> =
                        r.success_by_case().iter().map(|(c, k, n)| format!("case {c}: {k}/{n}")).collect();
                    let by_case = if by_case.is_empty() { String::new() } else { format!(" ({})", by_case.join(", ")) };
                    println!("success rate {:.2}{by_case}", s as f64 / n);
                }
            };
            let rec = record.as_deref();
            fn eval_and_show<B: rocp_gpu::backend::Backend>(
                be: &B,
                dir: &std::path::Path,
                episodes: usize,
                seed: u64,
                rec: Option<&std::path::Path>,
                save: bool,
                show: impl Fn(&rocp_gpu::train::eval::EvalSummary),
            ) -> anyhow::Result<()> {
                let r = rocp_gpu::train::eval::eval_checkpoint(be, dir, episodes, seed, rec)?;
                show(&r);
                if save {
                    let p = r.to_saved(be, dir, seed)?.save(dir)?;
                    println!("saved to {}", p.display());
                }
                Ok(())
            }
            on_device(
                &device,
                |be| eval_and_show(be, &checkpoint, episodes, seed, rec, save, f),
                |be| eval_and_show(be, &checkpoint, episodes, seed, rec, save, f),
            )?;
            if let Some(r) = rec {
                println!("recorded to {}", r.display());
            }
        }
        Command::Info => print!("{}", rocp_gpu::info::report()),
        Command::Envs { what: None } => print!("{}", rocp_envs::envs_table()),
        Command::Envs { what: Some(EnvsWhat::Render { env, policy, seed, out }) } => {
            let r = rocp_envs::render_episode(&env, &policy, seed, &out).map_err(|e| anyhow::anyhow!("{e}"))?;
            println!(
                "{}: {} policy, seed {}, {} steps, return {:.3}{} -> {}",
                r.id,
                r.policy,
                r.seed,
                r.steps,
                r.episode_return,
                r.success.map(|s| format!(", success {s}")).unwrap_or_default(),
                r.out.display()
            );
        }
        Command::Bench { what } => match what {
            BenchWhat::Rnn { samples, cells, cpu_only, modules, threads, torch, no_torch } => {
                let cells = cells.iter().map(|c| parse_cell(c)).collect::<anyhow::Result<Vec<_>>>()?;
                let torch = bench::torch::Torch::start(&bench::torch::Choice::new(torch, no_torch))?;
                let threads = bench::torch::thread_counts(&threads);
                print!(
                    "{}",
                    bench::rnn::table(&bench::rnn::run(samples.max(1), &cells, cpu_only, &modules, &threads, torch)?)
                );
            }
            BenchWhat::Update { samples, algos, software, no_cpu, seeds, size, threads, torch, no_torch, lengths } => {
                let size: bench::update::Size = size.parse()?;
                let torch = bench::torch::Torch::start(&bench::torch::Choice::new(torch, no_torch))?;
                let threads = bench::torch::thread_counts(&threads);
                let rep = bench::update::run(
                    samples.max(1),
                    &algos,
                    &lengths,
                    software,
                    !no_cpu,
                    size,
                    seeds,
                    &threads,
                    torch,
                )?;
                print!("{}", bench::update::table(&rep, size));
            }
            BenchWhat::Act { samples } => print!("{}", bench::act::table(&bench::act::run(samples.max(1))?)),
            BenchWhat::Envs { seconds } => print!("{}", rocp_envs::bench_table(&rocp_envs::bench_envs(seconds))),
            BenchWhat::Kernels { samples, all_kernels } => {
                let rows = bench::kernels::run(samples.max(1), all_kernels)?;
                print!("{}", bench::kernels::table(&rows));
                print!("{}", bench::kernels::gates_table());
            }
        },
    }
    Ok(ExitCode::SUCCESS)
}

fn parse_cell(s: &str) -> anyhow::Result<rocp_gpu::backend::Cell> {
    use rocp_gpu::backend::Cell;
    match s {
        "lstm" => Ok(Cell::Lstm),
        "gru" => Ok(Cell::Gru),
        "vrnn" | "rnn" => Ok(Cell::Vrnn),
        o => anyhow::bail!("unknown cell '{o}'; valid cells: lstm, gru, vrnn"),
    }
}

fn main() -> ExitCode {
    rocp_gpu::store::ignore_file_size_signal();
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
