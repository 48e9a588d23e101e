//! Run metrics as MCAP (one `metrics.mcap` per run, viewable in Foxglove): JSON messages with
//! `jsonschema` schemas of flat numeric fields, every message carrying `step` and `wall_s`,
//! `log_time` in wall-clock nanoseconds, and the run's resolved config in a Metadata record.
//! The writer flushes a chunk at every evaluation, so a killed run keeps what it logged.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};

/// Channels and their fields (besides `step` and `wall_s`), CleanRL/SB3-style names.
pub const CHANNELS: &[(&str, &[&str])] = &[
    ("/train/episode", &["episodic_return", "episodic_length"]),
    ("/eval", &["eval_return_mean", "eval_return_min", "eval_return_max", "eval_length", "success_rate"]),
    (
        "/update",
        &[
            "updates",
            "qf1_values",
            "qf2_values",
            "qf_corr",
            "qf1_loss",
            "qf2_loss",
            "actor_loss",
            "alpha",
            "alpha_loss",
            "entropy",
        ],
    ),
    ("/perf", &["env_steps_per_s", "updates_per_s", "ms_per_update"]),
];

fn schema(fields: &[&str]) -> String {
    let mut props = serde_json::Map::new();
    for f in ["step", "wall_s"].iter().chain(fields) {
        props.insert(f.to_string(), serde_json::json!({"type": "number"}));
    }
    serde_json::json!({"type": "object", "properties": props, "required": ["step", "wall_s"]}).to_string()
}

pub struct MetricsWriter {
    w: Option<mcap::Writer<BufWriter<File>>>,
    channels: BTreeMap<&'static str, u16>,
    seq: u32,
    /// The same open file, for `sync` (a handle, not the path: the file may have been renamed)
    file: File,
    pub path: PathBuf,
}

fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

impl MetricsWriter {
    /// Create `path` and write the run's metadata (`name` = "run").
    pub fn create(path: &Path, metadata: BTreeMap<String, String>) -> Result<MetricsWriter> {
        let f = File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let file = f.try_clone().with_context(|| format!("opening {}", path.display()))?;
        let start = || -> Result<_> {
            let mut w = mcap::WriteOptions::new()
                .compression(Some(mcap::Compression::Zstd))
                .profile("")
                .library(concat!("rocp-gpu ", env!("CARGO_PKG_VERSION")))
                .create(BufWriter::new(f))?;
            let mut channels = BTreeMap::new();
            for (topic, fields) in CHANNELS {
                let sid = w.add_schema(topic.trim_start_matches('/'), "jsonschema", schema(fields).as_bytes())?;
                let cid = w.add_channel(sid, topic, "json", &BTreeMap::new())?;
                channels.insert(*topic, cid);
            }
            w.write_metadata(&mcap::records::Metadata { name: "run".into(), metadata })?;
            Ok((w, channels))
        };
        let (w, channels) = start().with_context(|| format!("writing {}", path.display()))?;
        Ok(MetricsWriter { w: Some(w), channels, seq: 0, file, path: path.to_path_buf() })
    }

    /// One message on `topic`; `None` fields are left out (e.g. Q2 for DDPG).
    pub fn log(&mut self, topic: &str, step: u64, wall_s: f64, fields: &[(&str, Option<f64>)]) -> Result<()> {
        let cid = *self.channels.get(topic).ok_or_else(|| anyhow!("unknown metrics channel {topic}"))?;
        let mut m = serde_json::Map::new();
        m.insert("step".into(), serde_json::json!(step));
        m.insert("wall_s".into(), serde_json::json!(wall_s));
        for (k, v) in fields {
            if let Some(v) = v.filter(|v| v.is_finite()) {
                m.insert(k.to_string(), serde_json::json!(v));
            }
        }
        let data = serde_json::Value::Object(m).to_string();
        self.seq += 1;
        let t = now_ns();
        let header = mcap::records::MessageHeader { channel_id: cid, sequence: self.seq, log_time: t, publish_time: t };
        let path = &self.path;
        self.w
            .as_mut()
            .expect("writer open")
            .write_to_known_channel(&header, data.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }

    /// Close the current chunk and hand it to the OS (a kill after this loses nothing; see `sync`).
    pub fn flush(&mut self) -> Result<()> {
        let path = &self.path;
        self.w.as_mut().expect("writer open").flush().with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }

    /// Flush, then make what is written durable (fsync): taken before each checkpoint, so that
    /// after a power cut the metrics still reach the checkpoint a resume continues from.
    pub fn sync(&mut self) -> Result<()> {
        self.flush()?;
        self.file.sync_all().with_context(|| format!("syncing {} to disk", self.path.display()))
    }

    /// Write the summary and footer.
    pub fn finish(mut self) -> Result<()> {
        if let Some(mut w) = self.w.take() {
            w.finish().with_context(|| format!("writing {}", self.path.display()))?;
        }
        Ok(())
    }
}

impl Drop for MetricsWriter {
    fn drop(&mut self) {
        if let Some(w) = self.w.as_mut() {
            let _ = w.finish();
        }
    }
}

/// One message read back.
#[derive(Clone, Debug)]
pub struct Message {
    pub topic: String,
    pub fields: serde_json::Map<String, serde_json::Value>,
}

impl Message {
    pub fn get(&self, k: &str) -> Option<f64> {
        self.fields.get(k).and_then(|v| v.as_f64())
    }
}

/// Every message of a metrics file, in order, and whether the file ended cleanly. A file cut off
/// by a killed run yields the messages of its complete chunks.
pub fn read(path: &Path) -> Result<(Vec<Message>, bool)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    // the reader checks the magic only lazily, and would take any file for an empty cut-off one
    if !bytes.starts_with(mcap::MAGIC) {
        bail!("{} is not an MCAP file (it does not start with MCAP's magic bytes)", path.display());
    }
    let stream =
        mcap::MessageStream::new(&bytes).map_err(|e| anyhow!("{} is not an MCAP file: {e}", path.display()))?;
    let mut out = Vec::new();
    let mut complete = true;
    for m in stream {
        match m {
            Ok(m) => {
                let fields: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&m.data)
                    .map_err(|e| anyhow!("{}: message on {} is not JSON: {e}", path.display(), m.channel.topic))?;
                out.push(Message { topic: m.channel.topic.clone(), fields });
            }
            Err(_) => {
                complete = false;
                break;
            }
        }
    }
    Ok((out, complete))
}

/// The run's metadata record (config, seed, device, version, git revision).
/// A message's topic and its fields as text.
pub type MessageContent = (String, Vec<(String, String)>);

/// What an exact resume or a batched seed must reproduce of a run's metrics: every message but
/// `/perf`, without `wall_s`, values as text; and whether the file was finished.
pub fn deterministic_content(path: &Path) -> Result<(Vec<MessageContent>, bool)> {
    let (msgs, complete) = read(path)?;
    let v = msgs
        .iter()
        .filter(|m| m.topic != "/perf")
        .map(|m| {
            let fields = m.fields.iter().filter(|(k, _)| *k != "wall_s").map(|(k, v)| (k.clone(), v.to_string()));
            (m.topic.clone(), fields.collect())
        })
        .collect();
    Ok((v, complete))
}

pub fn metadata(path: &Path) -> Result<BTreeMap<String, String>> {
    metadata_named(path, "run")
}

/// The first Metadata record called `name` (`run` in metrics files, `eval` in evaluation
/// recordings). Found in a file cut off by a killed process too: it is written before any data.
pub fn metadata_named(path: &Path, name: &str) -> Result<BTreeMap<String, String>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    for rec in mcap::read::LinearReader::new(&bytes).map_err(|e| anyhow!("{}: {e}", path.display()))? {
        match rec {
            Ok(mcap::records::Record::Metadata(m)) if m.name == name => return Ok(m.metadata),
            Ok(_) => {}
            // the end of a cut-off file
            Err(_) => break,
        }
    }
    bail!("{}: no {name} metadata", path.display())
}

/// `rocp-gpu export csv RUN_DIR`: one CSV per channel (`train_episode.csv`, `eval.csv`, ...)
/// in the run directory. `RUN_DIR/metrics.mcap` names its run directory.
pub fn export_csv(run_dir: &Path) -> Result<Vec<PathBuf>> {
    let run_dir = match run_dir.parent() {
        Some(dir) if run_dir.is_file() && run_dir.file_name().is_some_and(|n| n == "metrics.mcap") => dir,
        _ => run_dir,
    };
    if !run_dir.is_dir() {
        let what = if run_dir.exists() { "a file, not a run directory" } else { "no such run directory" };
        bail!("{}: {what}", run_dir.display());
    }
    let path = run_dir.join("metrics.mcap");
    if !path.is_file() {
        bail!("{}: not a run directory (no metrics.mcap)", run_dir.display());
    }
    let (msgs, _) = read(&path)?;
    let mut written = Vec::new();
    for (topic, fields) in CHANNELS {
        let cols: Vec<&str> = ["step", "wall_s"].iter().chain(fields.iter()).copied().collect();
        let mut text = cols.join(",") + "\n";
        for m in msgs.iter().filter(|m| m.topic == *topic) {
            let row: Vec<String> =
                cols.iter().map(|c| m.fields.get(*c).map(|v| v.to_string()).unwrap_or_default()).collect();
            text += &(row.join(",") + "\n");
        }
        let path = run_dir.join(format!("{}.csv", topic.trim_start_matches('/').replace('/', "_")));
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
    }
    Ok(written)
}
