//! Pictures and the throughput bench.

use rocp_envs::{
    bench_envs, bench_table, make, registry, render_episode, render_record, run_episode, scripted_policy, EnvError,
};
use std::path::PathBuf;

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rocp-envs-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Dark pixels (sum of RGB < 300) in a horizontal band of the image.
fn dark_pixels(img: &image::RgbImage, y0: u32, y1: u32) -> usize {
    let mut n = 0;
    for y in y0..y1.min(img.height()) {
        for x in 0..img.width() {
            let p = img.get_pixel(x, y).0;
            if (p[0] as u32 + p[1] as u32 + p[2] as u32) < 300 {
                n += 1;
            }
        }
    }
    n
}

#[test]
fn renders_png_with_text_and_svg_for_every_domain() {
    let dir = tmp_dir("render");
    for (id, policy) in [
        ("pendulum", "scripted"),
        ("cartpole-swingup-p", "scripted"),
        ("cartpole-balance", "random"),
        ("reacher-pomdp", "scripted"),
        ("watermaze", "scripted"),
        ("watermaze-mdp", "random"),
        ("push-r-bump", "scripted"),
        ("push-r-bump", "random"),
    ] {
        let png = dir.join(format!("{id}-{policy}.png"));
        let sum = render_episode(id, policy, 3, &png).unwrap();
        assert_eq!(sum.id, id);
        assert!(sum.steps > 0);
        let img = image::open(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (1200, 800));
        // The title line is text drawn with the embedded font (no system fonts): the top 34 px
        // hold dark glyph pixels. Measured: 2036–2891 for these titles.
        let title = dark_pixels(&img, 0, 34);
        assert!(title > 800, "{id}: title has {title} dark pixels");
        // And the plot itself is drawn.
        // Measured: 10 217–41 230 dark pixels below the title.
        assert!(dark_pixels(&img, 34, 800) > 5000, "{id}: empty plot");

        let svg = dir.join(format!("{id}-{policy}.svg"));
        render_episode(id, policy, 3, &svg).unwrap();
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.starts_with("<svg") && text.contains("</svg>"));
        assert!(text.contains(id), "{id}: title missing from the svg");
    }
    // Errors: unknown env, unknown policy, bad extension.
    assert!(matches!(render_episode("nope", "random", 0, &dir.join("x.png")), Err(EnvError::UnknownEnv { .. })));
    assert!(matches!(render_episode("pendulum", "greedy", 0, &dir.join("x.png")), Err(EnvError::UnknownPolicy { .. })));
    assert!(matches!(render_episode("pendulum", "random", 0, &dir.join("x.jpg")), Err(EnvError::Render(_))));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bench_covers_every_env() {
    let rows = bench_envs(0.02);
    assert_eq!(rows.len(), registry().len());
    for (r, s) in rows.iter().zip(registry()) {
        assert_eq!(r.id, s.id);
        assert!(r.steps_per_sec > 0.0 && r.min_steps_per_sec <= r.steps_per_sec);
        assert!(r.steps_per_sec <= r.max_steps_per_sec && r.repeats == 5);
    }
    let table = bench_table(&rows);
    assert!(table.lines().count() == rows.len() + 1);
}

#[test]
fn render_record_draws_a_given_episode_and_checks_its_shape() {
    let dir = tmp_dir("record");
    let mut env = make("push-r-bump", 5).unwrap();
    let mut pol = scripted_policy("push-r-bump").unwrap();
    let mut rec = run_episode(env.as_mut(), pol.as_mut(), Some(5)).unwrap();
    let png = dir.join("rec.png");
    render_record("push-r-bump", &rec, "a recorded episode", &png).unwrap();
    let img = image::open(&png).unwrap().to_rgb8();
    assert!(dark_pixels(&img, 34, 800) > 5000, "empty plot");
    let svg = dir.join("rec.svg");
    render_record("push-r-bump", &rec, "a recorded episode", &svg).unwrap();
    assert!(std::fs::read_to_string(&svg).unwrap().contains("a recorded episode"));
    // states and observations need one entry more than actions
    rec.states.pop();
    assert!(matches!(render_record("push-r-bump", &rec, "t", &png), Err(EnvError::Render(_))));
    assert!(matches!(render_record("nope", &rec, "t", &png), Err(EnvError::UnknownEnv { .. })));
}
