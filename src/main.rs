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
    /// List every GPU adapter (backend, type, driver, limits, features) and the device `auto` picks.
    Info,
    /// Benchmarks: medians of repeated runs, every available backend in one process.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
}

#[derive(Subcommand)]
enum BenchWhat {
    /// GEMM at the shapes training uses (10x512x1024, 2000x512x1024, 1024^3, 5 modules) on the
    /// CPU backend and every wgpu adapter; GFLOP/s and the ratio to the CPU backend.
    Kernels {
        /// Timed samples per case (the median is reported).
        #[arg(long, default_value_t = 5)]
        samples: usize,
        /// Also time the workgroup-memory GEMM kernel on software adapters (slow there).
        #[arg(long)]
        all_kernels: bool,
    },
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Info => print!("{}", rocp_gpu::info::report()),
        Command::Bench { what } => match what {
            BenchWhat::Kernels { samples, all_kernels } => {
                let rows = bench::kernels::run(samples.max(1), all_kernels)?;
                print!("{}", bench::kernels::table(&rows));
            }
        },
    }
    Ok(())
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
