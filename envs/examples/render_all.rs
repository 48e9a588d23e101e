//! Draw one scripted and one random episode of every domain into a folder.
//! `cargo run --release --example render_all -- OUT_DIR [png|svg]`
fn main() {
    let dir = std::env::args().nth(1).unwrap_or_else(|| "renders".into());
    let ext = std::env::args().nth(2).unwrap_or_else(|| "png".into());
    std::fs::create_dir_all(&dir).unwrap();
    for id in ["pendulum", "cartpole-balance", "cartpole-swingup", "reacher-pomdp", "watermaze", "push-r-bump"] {
        for pol in ["scripted", "random"] {
            let out = std::path::Path::new(&dir).join(format!("{id}-{pol}.{ext}"));
            let s = rocp_envs::render_episode(id, pol, 3, &out).unwrap();
            println!("{} {} return {:.2} steps {} -> {}", id, pol, s.episode_return, s.steps, out.display());
        }
    }
}
