//! Mean returns of the scripted and random policies on every env (what the test thresholds were
//! set from). `cargo run --release --example scripted_returns -- [episodes]`
use rocp_envs::{make, random_policy, registry, run_episode, scripted_policy};

fn main() {
    let n: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(50);
    println!("{:<20} {:>10} {:>10} {:>10} {:>10} {:>8}", "id", "scripted", "min", "random", "succ", "len");
    for spec in registry() {
        let mut env = make(spec.id, 0).unwrap();
        let mut pol = scripted_policy(spec.id).unwrap();
        let (mut sum, mut mn, mut succ, mut len) = (0.0, f64::INFINITY, 0, 0);
        for s in 0..n {
            let rec = run_episode(env.as_mut(), pol.as_mut(), Some(s)).unwrap();
            sum += rec.episode_return;
            mn = mn.min(rec.episode_return);
            succ += rec.success.unwrap_or(false) as usize;
            len += rec.len();
        }
        let mut rsum = 0.0;
        for s in 0..n {
            let mut rp = random_policy(spec.act_dim, s);
            rsum += run_episode(env.as_mut(), rp.as_mut(), Some(s)).unwrap().episode_return;
        }
        println!(
            "{:<20} {:>10.2} {:>10.2} {:>10.2} {:>10} {:>8.1}",
            spec.id,
            sum / n as f64,
            mn,
            rsum / n as f64,
            succ,
            len as f64 / n as f64
        );
    }
}
