//! Single-thread environment throughput (`rocp-gpu bench envs`).

use crate::{make, registry, Rng};
use std::time::Instant;

/// One env's throughput.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchRow {
    pub id: &'static str,
    /// Median over `repeats` of steps per second (random actions, resets included).
    pub steps_per_sec: f64,
    /// Slowest and fastest repeat.
    pub min_steps_per_sec: f64,
    pub max_steps_per_sec: f64,
    pub repeats: usize,
    /// Steps taken over all repeats.
    pub steps: u64,
}

const REPEATS: usize = 5;

/// Steps/s of every env on one thread: `REPEATS` = 5 timed repeats of at least
/// `min_seconds_per_env / 5` each, random actions drawn beforehand (not timed), resets included
/// in the time, the observation written into a reused buffer ([`crate::Env::step_into`]).
pub fn bench_envs(min_seconds_per_env: f64) -> Vec<BenchRow> {
    registry()
        .iter()
        .map(|spec| {
            let mut env = make(spec.id, 0).expect("registered id");
            let mut rng = Rng::new(1);
            let n_actions = 4096;
            let actions: Vec<f64> = (0..n_actions * spec.act_dim).map(|_| rng.uniform_range(-1.0, 1.0)).collect();
            let mut obs = vec![0.0; spec.obs_dim];
            env.reset_into(Some(0), &mut obs).expect("obs buffer");
            let per_repeat = (min_seconds_per_env / REPEATS as f64).max(1e-3);
            let mut rates = Vec::with_capacity(REPEATS);
            let mut total = 0u64;
            let mut k = 0usize;
            // One untimed warm-up pass.
            for _ in 0..1000 {
                let a = &actions[k * spec.act_dim..(k + 1) * spec.act_dim];
                k = (k + 1) % n_actions;
                let out = env.step_into(a, &mut obs).expect("valid action");
                if out.terminated || out.truncated {
                    env.reset_into(None, &mut obs).expect("obs buffer");
                }
            }
            for _ in 0..REPEATS {
                let t0 = Instant::now();
                let mut steps = 0u64;
                loop {
                    for _ in 0..256 {
                        let a = &actions[k * spec.act_dim..(k + 1) * spec.act_dim];
                        k = (k + 1) % n_actions;
                        let out = env.step_into(a, &mut obs).expect("valid action");
                        if out.terminated || out.truncated {
                            env.reset_into(None, &mut obs).expect("obs buffer");
                        }
                    }
                    steps += 256;
                    if t0.elapsed().as_secs_f64() >= per_repeat {
                        break;
                    }
                }
                let dt = t0.elapsed().as_secs_f64();
                rates.push(steps as f64 / dt);
                total += steps;
            }
            rates.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
            BenchRow {
                id: spec.id,
                steps_per_sec: rates[REPEATS / 2],
                min_steps_per_sec: rates[0],
                max_steps_per_sec: rates[REPEATS - 1],
                repeats: REPEATS,
                steps: total,
            }
        })
        .collect()
}

/// The bench rows as a text table.
pub fn bench_table(rows: &[BenchRow]) -> String {
    let mut out = format!("{:<20}  {:>14}  {:>14}  {:>14}\n", "id", "steps/s (med)", "min", "max");
    for r in rows {
        out.push_str(&format!(
            "{:<20}  {:>14.0}  {:>14.0}  {:>14.0}\n",
            r.id, r.steps_per_sec, r.min_steps_per_sec, r.max_steps_per_sec
        ));
    }
    out
}
