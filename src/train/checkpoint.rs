//! Checkpoints: everything a run needs to continue exactly where it was.
//!
//! `RUN_DIR/checkpoints/step-NNNNNNNNNN/` holds
//! - `{role}.safetensors` per parameter set (values, Adam moments, step count; f64),
//! - `actor.safetensors` / `actor_summarizer.safetensors` in `torch.nn` layout (f32, PyTorch
//!   names: load with `module.load_state_dict(safetensors.torch.load_file(...))`),
//! - `replay.safetensors` (the replay buffer),
//! - `state.json` (counters, log α and its optimizer, every RNG position, the open evaluation
//!   window's statistics),
//! - `manifest.json`, written last: the FNV-1a hash of every file. A checkpoint without a
//!   manifest, or whose files do not match it, is reported and skipped.
//!
//! Checkpoints are taken every `checkpoint_every` steps, at the end of the run and when a
//! signal stops it, anywhere in an episode (state.json then holds the open episode's actions,
//! replay.safetensors the open episode and, for recurrent agents, acting.safetensors the
//! acting copy the episode runs with). They are written to a temporary folder and renamed.
//! The two newest are kept.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::store::{fnv1a, hash_and_sync, sync_dir, sync_file};

#[derive(Serialize, Deserialize)]
struct Manifest {
    step: u64,
    files: BTreeMap<String, String>,
}

/// Finish a checkpoint written into `tmp`: hash its files, write the manifest, move it into
/// place as `checkpoints/step-N`, and keep the two newest. Until the rename, the checkpoint is
/// a folder `latest_valid` never looks at; an error on the way (a full disk, a file-size limit)
/// leaves the previous checkpoints as they were. Every file, and the rename, is on disk
/// (fsync) before an older checkpoint is deleted: a power cut or a crashed node at any point
/// leaves at least one valid checkpoint, where the OS's write-back alone could hold back both
/// of the newest two.
pub fn commit(run_dir: &Path, tmp: &Path, step: u64) -> Result<PathBuf> {
    let mut files = BTreeMap::new();
    for e in std::fs::read_dir(tmp).with_context(|| format!("reading {}", tmp.display()))? {
        let p = e?.path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        files.insert(name, format!("{:016x}", hash_and_sync(&p)?));
    }
    let manifest = tmp.join("manifest.json");
    std::fs::write(&manifest, serde_json::to_string_pretty(&Manifest { step, files })?)
        .with_context(|| format!("writing {}", manifest.display()))?;
    sync_file(&manifest)?;
    sync_dir(tmp)?;
    let dst = run_dir.join("checkpoints").join(format!("step-{step:010}"));
    if dst.exists() {
        std::fs::remove_dir_all(&dst).with_context(|| format!("removing {}", dst.display()))?;
    }
    std::fs::rename(tmp, &dst).with_context(|| format!("moving checkpoint to {}", dst.display()))?;
    sync_dir(&run_dir.join("checkpoints"))?;
    let mut all = list(run_dir)?;
    while all.len() > 2 {
        let old = all.remove(0);
        let _ = std::fs::remove_dir_all(old);
    }
    Ok(dst)
}

/// The temporary folder of a checkpoint being written (`checkpoints/incomplete`). It is
/// removed when dropped, unless [`commit`] moved it into place first: a write that fails
/// leaves nothing behind. Derefs to its path.
pub struct Pending(PathBuf);

impl std::ops::Deref for Pending {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Pending {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Pending {
    fn drop(&mut self) {
        if self.0.exists() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// A fresh temporary folder for the next checkpoint.
pub fn begin(run_dir: &Path) -> Result<Pending> {
    let tmp = run_dir.join("checkpoints").join("incomplete");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).with_context(|| format!("removing {}", tmp.display()))?;
    }
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    Ok(Pending(tmp))
}

fn list(run_dir: &Path) -> Result<Vec<PathBuf>> {
    let dir = run_dir.join("checkpoints");
    if !dir.exists() {
        return Ok(Vec::new());
    }
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().map(|n| n.to_string_lossy().starts_with("step-")).unwrap_or(false))
        .collect();
    v.sort();
    Ok(v)
}

/// Check a checkpoint against its manifest.
pub fn verify(ckpt: &Path) -> Result<u64> {
    let text = std::fs::read_to_string(ckpt.join("manifest.json"))
        .map_err(|_| anyhow!("{}: no manifest (incomplete checkpoint)", ckpt.display()))?;
    let m: Manifest =
        serde_json::from_str(&text).map_err(|e| anyhow!("{}: manifest.json is corrupt: {e}", ckpt.display()))?;
    for (name, hash) in &m.files {
        let bytes = std::fs::read(ckpt.join(name)).map_err(|_| anyhow!("{}: missing {name}", ckpt.display()))?;
        if format!("{:016x}", fnv1a(&bytes)) != *hash {
            bail!("{}: {name} is corrupt or truncated (hash mismatch)", ckpt.display());
        }
    }
    Ok(m.step)
}

/// Every valid checkpoint of a run, oldest first, with its step; invalid ones are reported on
/// stderr and skipped.
pub fn valid_steps(run_dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let all = list(run_dir)?;
    if all.is_empty() {
        bail!("{}: no checkpoint to resume from (checkpoints/ holds none)", run_dir.display());
    }
    let (mut out, mut skipped) = (Vec::new(), Vec::new());
    for c in all {
        match verify(&c) {
            Ok(step) => out.push((step, c)),
            Err(e) => skipped.push(format!("{e:#}")),
        }
    }
    if out.is_empty() {
        bail!(
            "{}: no valid checkpoint to resume from, every checkpoint is corrupt: {}",
            run_dir.display(),
            skipped.join("; ")
        );
    }
    for e in &skipped {
        eprintln!("warning: skipping checkpoint: {e}");
    }
    Ok(out)
}

/// The newest valid checkpoint of a run, to resume from; invalid newer ones are reported on
/// stderr and skipped.
pub fn latest_valid(run_dir: &Path) -> Result<(PathBuf, u64)> {
    latest_valid_for(run_dir, "to resume from")
}

/// [`latest_valid`], with the errors speaking of `purpose` ("to evaluate", "to resume from"):
/// `RUN: no checkpoint to evaluate`. When none is valid, the error line holds every reason.
pub fn latest_valid_for(run_dir: &Path, purpose: &str) -> Result<(PathBuf, u64)> {
    let all = list(run_dir)?;
    if all.is_empty() {
        bail!("{}: no checkpoint {purpose} (checkpoints/ holds none)", run_dir.display());
    }
    let mut skipped = Vec::new();
    for c in all.iter().rev() {
        match verify(c) {
            Ok(step) => {
                for e in &skipped {
                    eprintln!("warning: skipping checkpoint: {e}");
                }
                return Ok((c.clone(), step));
            }
            Err(e) => skipped.push(format!("{e:#}")),
        }
    }
    bail!("{}: no valid checkpoint {purpose}, every checkpoint is corrupt: {}", run_dir.display(), skipped.join("; "))
}

/// Refuse to start a fresh run in a folder that already holds one (its config, metrics and
/// checkpoints would be overwritten or mixed with the new run's).
pub fn ensure_no_run(dir: &Path) -> Result<()> {
    if dir.is_file() {
        bail!("--out {} is a file, not a run directory", dir.display());
    }
    if ["config.toml", "metrics.mcap", "checkpoints"].iter().any(|f| dir.join(f).exists()) {
        bail!(
            "{d} already holds a run; continue it with `rocp-gpu train --resume {d}`, or pick another --out",
            d = dir.display()
        );
    }
    Ok(())
}
