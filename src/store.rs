//! Flat named arrays in safetensors files (f64), for checkpoints: parameter sets with their
//! optimizer state, replay buffers.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};

use crate::backend::{Backend, Scalar, TensorView};
use crate::nn::Params;

/// Ignore SIGXFSZ, whose default action kills the process when a write passes the file-size
/// limit (`ulimit -f`, RLIMIT_FSIZE): the write then fails with EFBIG and is reported like a full
/// disk, naming the file, and the previous checkpoint stays. Called first thing in `main`.
pub fn ignore_file_size_signal() {
    #[cfg(unix)]
    // SAFETY: installs the SIG_IGN disposition for one signal, before any other thread exists;
    // no handler code runs.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
}

/// FNV-1a, 64 bit: enough to catch truncated or corrupt files.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// Write a file through a temporary name and a rename, so readers never see half of it.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

/// Make a written file's data durable (fsync): a power cut or a node crash after this cannot
/// leave it empty or half written. Opened for writing, as Windows needs for its flush.
pub fn sync_file(path: &Path) -> Result<()> {
    let r = std::fs::OpenOptions::new().write(true).open(path).and_then(|f| f.sync_all());
    unsupported_is_ok(r).with_context(|| format!("syncing {} to disk", path.display()))
}

/// A file's FNV-1a hash, with the file made durable on the way: one open for both.
pub fn hash_and_sync(path: &Path) -> Result<u64> {
    use std::io::Read;
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    let mut bytes = Vec::new();
    f.read_to_end(&mut bytes).with_context(|| format!("reading {}", path.display()))?;
    unsupported_is_ok(f.sync_all()).with_context(|| format!("syncing {} to disk", path.display()))?;
    Ok(fnv1a(&bytes))
}

/// Make a folder's entries durable (fsync of the folder: the files created or renamed in it).
/// Windows has no such call, and its file system journals renames itself.
pub fn sync_dir(path: &Path) -> Result<()> {
    #[cfg(unix)]
    unsupported_is_ok(std::fs::File::open(path).and_then(|f| f.sync_all()))
        .with_context(|| format!("syncing {} to disk", path.display()))?;
    #[cfg(not(unix))]
    let _ = path;
    Ok(())
}

/// A file system that cannot fsync (some FUSE and network mounts answer EINVAL or ENOTSUP) is
/// no error: the files are written all the same, only not known to be on disk. An I/O error is.
fn unsupported_is_ok(r: std::io::Result<()>) -> std::io::Result<()> {
    match r {
        Err(e) if matches!(e.kind(), std::io::ErrorKind::Unsupported | std::io::ErrorKind::InvalidInput) => Ok(()),
        r => r,
    }
}

/// Write named f64 arrays as one safetensors file.
pub fn write_arrays(path: &Path, arrays: &[(&str, Vec<f64>)], meta: BTreeMap<String, String>) -> Result<()> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = arrays
        .iter()
        .map(|(n, v)| (n.to_string(), vec![v.len()], v.iter().flat_map(|x| x.to_le_bytes()).collect()))
        .collect();
    let views = bytes
        .iter()
        .map(|(n, s, b)| Ok((n.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F64, s.clone(), b)?)))
        .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
    safetensors::serialize_to_file(views, Some(meta.into_iter().collect()), path).map_err(|e| write_error(path, e))
}

/// A failed safetensors write as `writing PATH: OS error` (the OS error said once).
pub fn write_error(path: &Path, e: safetensors::SafeTensorError) -> anyhow::Error {
    match e {
        safetensors::SafeTensorError::IoError(io) => {
            anyhow::Error::new(io).context(format!("writing {}", path.display()))
        }
        other => anyhow!("writing {}: {other}", path.display()),
    }
}

/// Arrays by name and string metadata, as [`read_arrays`] returns them.
pub type ArraysAndMeta = (BTreeMap<String, Vec<f64>>, BTreeMap<String, String>);

/// Read a file written by [`write_arrays`]: arrays by name and the metadata.
pub fn read_arrays(path: &Path) -> Result<ArraysAndMeta> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let mut out = BTreeMap::new();
    for (n, t) in st.tensors() {
        out.insert(n, crate::nn::params::tensor_f64(&t)?);
    }
    let meta = meta.metadata().clone().map(|m| m.into_iter().collect()).unwrap_or_default();
    Ok((out, meta))
}

/// A parameter set with its optimizer state.
pub fn save_params<B: Backend>(be: &B, ps: &Params<B>, path: &Path) -> Result<()> {
    let f = |t: &B::Tensor| be.read(t).into_iter().map(|x| x.to_f64()).collect::<Vec<f64>>();
    let meta = BTreeMap::from([("adam_step".to_string(), ps.step.to_string())]);
    write_arrays(path, &[("values", f(&ps.values)), ("adam_m", f(&ps.m)), ("adam_v", f(&ps.v))], meta)
}

/// Group `g` of `groups` (one seed's networks) of a stacked set, in exactly the file a set of
/// that group's layout writes with [`save_params`].
pub fn save_params_group<B: Backend>(be: &B, ps: &Params<B>, g: usize, groups: usize, path: &Path) -> Result<()> {
    let [values, m, v] = ps.group_to_host(be, g, groups);
    let meta = BTreeMap::from([("adam_step".to_string(), ps.step.to_string())]);
    write_arrays(path, &[("values", values), ("adam_m", m), ("adam_v", v)], meta)
}

/// Load what [`save_params_group`] (or [`save_params`] of a one-seed set) wrote into group `g`.
pub fn load_params_group<B: Backend>(be: &B, ps: &mut Params<B>, g: usize, groups: usize, path: &Path) -> Result<()> {
    let (arrays, meta) = read_arrays(path)?;
    let (_, len) = ps.group_layout(groups);
    let mut data: Vec<&Vec<f64>> = Vec::new();
    for name in ["values", "adam_m", "adam_v"] {
        let v = arrays.get(name).ok_or_else(|| anyhow!("{}: missing {name}", path.display()))?;
        if v.len() != len {
            bail!("{}: {name} has {} values, the network has {len} (different architecture?)", path.display(), v.len());
        }
        data.push(v);
    }
    ps.group_from_host(be, g, groups, [data[0], data[1], data[2]]);
    ps.step = meta
        .get("adam_step")
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| anyhow!("{}: missing adam_step", path.display()))?;
    Ok(())
}

pub fn load_params<B: Backend>(be: &B, ps: &mut Params<B>, path: &Path) -> Result<()> {
    let (arrays, meta) = read_arrays(path)?;
    for (name, t) in [("values", &ps.values), ("adam_m", &ps.m), ("adam_v", &ps.v)] {
        let v = arrays.get(name).ok_or_else(|| anyhow!("{}: missing {name}", path.display()))?;
        if v.len() != t.len() {
            bail!(
                "{}: {name} has {} values, the network has {} (different architecture?)",
                path.display(),
                v.len(),
                t.len()
            );
        }
        be.write(t, &v.iter().map(|&x| B::Elem::from_f64(x)).collect::<Vec<_>>());
    }
    ps.step = meta
        .get("adam_step")
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| anyhow!("{}: missing adam_step", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_system_without_fsync_is_no_error_but_an_io_error_is() {
        use std::io::{Error, ErrorKind};
        #[cfg(unix)]
        for errno in [libc::EINVAL, libc::ENOTSUP, libc::ENOSYS] {
            assert!(unsupported_is_ok(Err(Error::from_raw_os_error(errno))).is_ok(), "errno {errno}");
        }
        #[cfg(unix)]
        for errno in [libc::EIO, libc::ENOSPC, libc::EDQUOT] {
            assert!(unsupported_is_ok(Err(Error::from_raw_os_error(errno))).is_err(), "errno {errno}");
        }
        assert!(unsupported_is_ok(Err(Error::from(ErrorKind::Unsupported))).is_ok());
        assert!(unsupported_is_ok(Err(Error::other("disk on fire"))).is_err());
        // and a real file and folder sync
        let d = std::env::temp_dir().join(format!("rocp-sync-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("f"), b"x").unwrap();
        sync_file(&d.join("f")).unwrap();
        sync_dir(&d).unwrap();
        assert!(sync_file(&d.join("missing")).unwrap_err().to_string().contains("missing"));
        assert_eq!(hash_and_sync(&d.join("f")).unwrap(), fnv1a(b"x"));
        assert!(hash_and_sync(&d.join("missing")).unwrap_err().to_string().contains("missing"));
        let _ = std::fs::remove_dir_all(&d);
    }
}
