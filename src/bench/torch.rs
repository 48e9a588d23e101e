//! PyTorch timed side by side: `tests/fixtures/bench_torch.py` (embedded in the binary) runs as
//! a server in a Python that has torch, and the bench commands interleave its samples with
//! theirs one by one (`bench::median_time_paired`), so both are measured on the same machine
//! under the same load, minute by minute.

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use anyhow::{bail, Context, Result};
use serde_json::{json, Value};

/// The reference benchmark (see its docstring).
pub const SCRIPT: &str = include_str!("../../tests/fixtures/bench_torch.py");

/// Which Python to time PyTorch with.
#[derive(Clone, Debug)]
pub enum Choice {
    /// `python3` if it imports torch, else none.
    Auto,
    /// This interpreter (an error if it cannot import torch).
    Python(String),
    Off,
}

impl Choice {
    pub fn new(python: Option<String>, off: bool) -> Choice {
        match (off, python) {
            (true, _) => Choice::Off,
            (false, Some(p)) => Choice::Python(p),
            (false, None) => Choice::Auto,
        }
    }
}

pub struct Torch {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    script: std::path::PathBuf,
    /// torch's version and the CPU model it reports.
    pub version: String,
    pub machine: String,
}

fn imports_torch(python: &str) -> bool {
    Command::new(python)
        .args(["-c", "import torch"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

impl Torch {
    /// Starts the server, or None when `choice` is `Off` or `Auto` finds no torch.
    pub fn start(choice: &Choice) -> Result<Option<Torch>> {
        let python = match choice {
            Choice::Off => return Ok(None),
            Choice::Auto if imports_torch("python3") => "python3".to_string(),
            Choice::Auto => return Ok(None),
            Choice::Python(p) if imports_torch(p) => p.clone(),
            Choice::Python(p) => bail!("--torch {p}: `{p} -c 'import torch'` fails"),
        };
        let script = std::env::temp_dir().join(format!("rocp-bench-torch-{}.py", std::process::id()));
        std::fs::write(&script, SCRIPT).with_context(|| format!("writing {}", script.display()))?;
        let mut child = Command::new(&python)
            .arg(&script)
            .arg("--serve")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting {python}"))?;
        let stdin = child.stdin.take().unwrap();
        let stdout = BufReader::new(child.stdout.take().unwrap());
        let mut t = Torch { child, stdin, stdout, script, version: String::new(), machine: String::new() };
        let hello = t.line()?;
        t.version = hello["torch"].as_str().unwrap_or("?").to_string();
        t.machine = hello["machine"].as_str().unwrap_or("?").to_string();
        Ok(Some(t))
    }

    fn line(&mut self) -> Result<Value> {
        let mut s = String::new();
        if self.stdout.read_line(&mut s)? == 0 {
            bail!("the PyTorch benchmark exited");
        }
        let v: Value = serde_json::from_str(&s).with_context(|| format!("PyTorch benchmark said: {s}"))?;
        if let Some(e) = v.get("error") {
            bail!("PyTorch benchmark: {e}");
        }
        Ok(v)
    }

    fn ask(&mut self, req: Value) -> Result<Value> {
        writeln!(self.stdin, "{req}")?;
        self.stdin.flush()?;
        let v = self.line();
        // let torch's OpenMP threads go to sleep before the next rocp-gpu row
        std::thread::sleep(std::time::Duration::from_millis(300));
        v
    }

    /// Prepares `bench rnn`'s 2x256 LSTM unroll at `threads`: its forward (`train` false) or
    /// forward + backward, warmed up and calibrated; `sample` then times it.
    pub fn prepare_rnn(&mut self, train: bool, threads: usize) -> Result<()> {
        let pass = if train { "train" } else { "forward" };
        self.ask(json!({"prepare": {"bench": "rnn", "pass": pass, "threads": threads}})).map(|_| ())
    }

    /// Prepares one update of `algo` (`bench update`'s shapes) at `threads`.
    pub fn prepare_update(&mut self, algo: &str, t: usize, size: &str, threads: usize) -> Result<()> {
        let req = json!({"prepare": {"bench": "update", "algo": algo, "t": t, "size": size, "threads": threads}});
        self.ask(req).map(|_| ())
    }

    /// One sample of the prepared workload: seconds per call (per update for TD3's cycles).
    pub fn sample(&mut self) -> Result<f64> {
        let v = self.ask(json!({"sample": true}))?;
        v["s"].as_f64().context("PyTorch benchmark: a sample without a time")
    }

    pub fn describe(&self) -> String {
        format!("PyTorch {} on this machine ({}), measured in this run", self.version, self.machine)
    }
}

impl Drop for Torch {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_file(&self.script);
    }
}

/// Runs `f` on a pool of `threads` threads (the CPU backend's products and unrolls use the
/// current pool's size).
pub fn with_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> Result<R> {
    Ok(rayon::ThreadPoolBuilder::new().num_threads(threads).build()?.install(f))
}

/// Thread counts to time: `list` if given, else 1 and every core.
pub fn thread_counts(list: &[usize]) -> Vec<usize> {
    if !list.is_empty() {
        return list.to_vec();
    }
    let all = super::super::backend::cpu::gemm_threads();
    if all > 1 {
        vec![1, all]
    } else {
        vec![1]
    }
}

/// The machine, for the tables: CPU model, cores, L2 per core (as the CPU backend reads it),
/// and the widest vector kernels the CPU backend runs on it.
pub fn machine() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    format!("{model}, {cores} cores, L2 {} KiB per core, {}", crate::backend::cpu::l2_bytes() / 1024, simd_tier())
}

/// "AVX-512", "AVX2 + FMA" (`Isa::name`) or the portable build's ("SSE2" on x86-64, "NEON" on
/// aarch64).
fn simd_tier() -> &'static str {
    match crate::backend::scalar::Isa::detect() {
        Some(isa) => isa.name(),
        None if cfg!(target_arch = "x86_64") => "SSE2",
        None if cfg!(target_arch = "aarch64") => "NEON",
        None => "portable",
    }
}
