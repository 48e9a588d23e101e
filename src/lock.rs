//! Advisory file locks (`flock`) that say who holds them: a run directory's `run.lock`, held by
//! the process that trains the run, and a sweep task's `tasks/task-N.lock`. The OS drops a lock
//! when its process ends, however it ends (SIGKILL, a node that reboots), so none goes stale.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

/// How long `try_lock` waits for a holder that is only looking (`is_held` of `rocp-gpu status`
/// holds a shared lock for a moment).
pub const LOOK_WAIT: Duration = Duration::from_secs(2);

/// Take the lock at `path` (created if missing), waiting up to `wait` while a process holds it;
/// `None` when one still does. The holder (pid, host, start time) is written into the file for
/// `holder`. A filesystem without locks only gets a warning: the lock is taken as held.
pub fn try_lock(path: &Path, wait: Duration) -> Result<Option<File>> {
    let f = OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    let t0 = Instant::now();
    loop {
        match f.try_lock() {
            Ok(()) => break,
            Err(std::fs::TryLockError::WouldBlock) if t0.elapsed() < wait => {
                std::thread::sleep(Duration::from_millis(50))
            }
            Err(std::fs::TryLockError::WouldBlock) => return Ok(None),
            Err(std::fs::TryLockError::Error(e)) => {
                eprintln!("warning: {}: cannot lock ({e}); not guarding against a second process", path.display());
                break;
            }
        }
    }
    // who holds it, for the error of the next process that tries (best effort: the lock is
    // what guards, not this text)
    let who = format!(
        "pid {} on {}, since {} UTC\n",
        std::process::id(),
        crate::sweep::hostname(),
        crate::sweep::format_utc(crate::sweep::now_unix())
    );
    let _ = f.set_len(0).and_then(|_| (&f).write_all(who.as_bytes()));
    Ok(Some(f))
}

/// Whether a process holds the lock at `path`: `None` when that cannot be told (no locks on
/// this filesystem). A missing file is no lock.
pub fn is_held(path: &Path) -> Option<bool> {
    let Ok(f) = File::open(path) else {
        return Some(false);
    };
    match f.try_lock_shared() {
        Ok(()) => Some(false),
        Err(std::fs::TryLockError::WouldBlock) => Some(true),
        Err(std::fs::TryLockError::Error(_)) => None,
    }
}

/// What the holder of the lock at `path` wrote there (`pid 123 on host, since ... UTC`).
pub fn holder(path: &Path) -> Option<String> {
    std::fs::read_to_string(path).ok().map(|s| s.trim().to_string()).filter(|s| !s.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_held_lock_is_refused_and_named_then_free_once_dropped() {
        let d = std::env::temp_dir().join(format!("rocp-lock-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join("run.lock");
        assert_eq!(is_held(&p), Some(false), "no file is no lock");
        let held = try_lock(&p, Duration::ZERO).unwrap().expect("a free lock is taken");
        assert_eq!(is_held(&p), Some(true));
        // a second open file description conflicts with the first, as a second process would
        assert!(try_lock(&p, Duration::from_millis(100)).unwrap().is_none());
        let who = holder(&p).unwrap();
        assert!(who.starts_with(&format!("pid {} on ", std::process::id())), "{who}");
        drop(held);
        assert_eq!(is_held(&p), Some(false));
        assert!(try_lock(&p, Duration::ZERO).unwrap().is_some());
        let _ = std::fs::remove_dir_all(&d);
    }
}
