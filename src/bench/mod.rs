//! `rocp-gpu bench ...`: timing with medians over repeated runs, every backend in one process
//! so ratios compare like with like.

pub mod act;
pub mod kernels;
pub mod rnn;
pub mod torch;
pub mod update;

use std::time::Instant;

/// Median of `samples` timings (seconds per call) of `f`, each sample calling it enough times
/// to last about `target_s`. `sync` waits for queued work (GPU) and is part of the timing.
pub fn median_time(mut f: impl FnMut(), mut sync: impl FnMut(), samples: usize, target_s: f64) -> f64 {
    // warm-up (pipeline compilation, first allocation) and calibration
    f();
    sync();
    let t0 = Instant::now();
    f();
    sync();
    let once = t0.elapsed().as_secs_f64().max(1e-7);
    let reps = ((target_s / once).floor() as usize).clamp(1, 10_000);
    let mut times: Vec<f64> = (0..samples)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..reps {
                f();
            }
            sync();
            t.elapsed().as_secs_f64() / reps as f64
        })
        .collect();
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    times[times.len() / 2]
}

/// The 1-minute load average (`/proc/loadavg`; NaN where there is none).
pub fn load_average() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(f64::NAN)
}
