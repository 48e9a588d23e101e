//! `rocp-gpu bench ...`: timing with medians over repeated runs, every backend in one process
//! so ratios compare like with like.

pub mod act;
pub mod kernels;
pub mod peak;
pub mod rnn;
pub mod torch;
pub mod update;

use std::time::Instant;

/// A markdown table of `rows` under `head`, each column as wide as its widest cell, the columns
/// in `left` left-aligned and the others right-aligned. A column whose every cell is "-" is
/// left out.
pub fn markdown_table(head: &[&str], rows: &[Vec<String>], left: &[usize]) -> String {
    let keep: Vec<usize> = (0..head.len()).filter(|&k| rows.iter().any(|r| r[k] != "-")).collect();
    let width = |k: usize| rows.iter().map(|r| r[k].chars().count()).chain([head[k].chars().count()]).max().unwrap();
    let line = |cells: Vec<&str>| {
        let parts: Vec<String> = keep
            .iter()
            .zip(cells)
            .map(|(&k, c)| {
                if left.contains(&k) {
                    format!(" {c:<w$} ", w = width(k))
                } else {
                    format!(" {c:>w$} ", w = width(k))
                }
            })
            .collect();
        format!("|{}|\n", parts.join("|"))
    };
    let mut s = line(keep.iter().map(|&k| head[k]).collect());
    s += &format!("|{}|\n", keep.iter().map(|&k| "-".repeat(width(k) + 2)).collect::<Vec<_>>().join("|"));
    for r in rows {
        s += &line(keep.iter().map(|&k| r[k].as_str()).collect());
    }
    s
}

/// Median of `samples` timings (seconds per call) of `f`, each sample calling it enough times
/// to last about `target_s`. `sync` waits for queued work (GPU) and is part of the timing.
pub fn median_time(f: impl FnMut(), sync: impl FnMut(), samples: usize, target_s: f64) -> f64 {
    median_time_paired(f, sync, samples, target_s, None::<fn() -> anyhow::Result<f64>>).unwrap().0
}

/// `median_time`, with another program's samples (`other`: one sample, seconds per call)
/// interleaved with ours, ABBA: its sample after ours at even samples, before at odd ones.
/// A shared machine's speed drifts from minute to minute (±30 % on a 2-core VM); timed this
/// way, both programs see the same drift and their ratio does not move with it. Returns the
/// two medians.
pub fn median_time_paired(
    mut f: impl FnMut(),
    mut sync: impl FnMut(),
    samples: usize,
    target_s: f64,
    mut other: Option<impl FnMut() -> anyhow::Result<f64>>,
) -> anyhow::Result<(f64, Option<f64>)> {
    // warm-up (pipeline compilation, first allocation) and calibration
    f();
    sync();
    let t0 = Instant::now();
    f();
    sync();
    let once = t0.elapsed().as_secs_f64().max(1e-7);
    let reps = ((target_s / once).floor() as usize).clamp(1, 10_000);
    let (mut ours, mut theirs) = (Vec::with_capacity(samples), Vec::with_capacity(samples));
    for i in 0..samples {
        if let (Some(o), 1) = (other.as_mut(), i % 2) {
            theirs.push(o()?);
        }
        let t = Instant::now();
        for _ in 0..reps {
            f();
        }
        sync();
        ours.push(t.elapsed().as_secs_f64() / reps as f64);
        if let (Some(o), 0) = (other.as_mut(), i % 2) {
            theirs.push(o()?);
        }
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    Ok((median(ours), other.is_some().then(|| median(theirs))))
}

/// The 1-minute load average (`/proc/loadavg`; NaN where there is none).
pub fn load_average() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(f64::NAN)
}

#[cfg(test)]
mod tests {
    use std::cell::RefCell;

    #[test]
    fn paired_samples_alternate_abba() {
        // our calls are 'f', theirs 'o': warm-up and calibration first, then ABBA
        let log = RefCell::new(String::new());
        let mut theirs = [4.0, 1.0, 3.0, 2.0, 5.0].into_iter();
        let (_, median) = super::median_time_paired(
            || log.borrow_mut().push('f'),
            || {},
            5,
            0.0,
            Some(|| {
                log.borrow_mut().push('o');
                Ok(theirs.next().unwrap())
            }),
        )
        .unwrap();
        // ff | fo of fo of fo
        assert_eq!(log.into_inner(), "fffooffooffo");
        assert_eq!(median, Some(3.0));
    }

    #[test]
    fn markdown_tables_leave_out_empty_columns() {
        let rows = vec![
            vec!["rsac".to_string(), "-".to_string(), "12.5".to_string()],
            vec!["sac".to_string(), "-".to_string(), "3.0".to_string()],
        ];
        let t = super::markdown_table(&["algo", "dispatches", "ms"], &rows, &[0]);
        assert_eq!(t, "| algo |   ms |\n|------|------|\n| rsac | 12.5 |\n| sac  |  3.0 |\n");
    }
}
