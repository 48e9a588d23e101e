//! Single-thread env throughput, as `rocp-gpu bench envs` prints it.
//! `cargo run --release --example bench -- [seconds_per_env]`
fn main() {
    let secs: f64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(2.0);
    print!("{}", rocp_envs::bench_table(&rocp_envs::bench_envs(secs)));
}
