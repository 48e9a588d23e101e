//! `rocp-gpu bench act`: the cost of acting, one action of the paper's actor (RSAC: LSTM 2x256
//! and MLP 256x256; SAC: the MLP alone) with its state carried, and one refresh of the acting
//! copy (an episode end), with the networks on the training backend or on the CPU backend.
//! This is the measurement behind `acting_device = "auto"`.

use anyhow::Result;

use super::median_time;
use crate::algo::{Acting, ActingDevice, Agent, AgentConfig};
use crate::backend::cpu::CpuBackend;
use crate::backend::device;
use crate::backend::gpu::GpuBackend;
use crate::backend::Backend;

pub struct Row {
    pub algo: String,
    pub train: String,
    pub acting: String,
    pub act_ms: f64,
    pub refresh_ms: f64,
}

/// pendulum-p-like sizes: observation 3, action 1.
const OBS: usize = 3;
const ACT: usize = 1;

fn time_acting<B: Backend>(
    be: &B,
    sync: &dyn Fn(),
    label: &str,
    algo: &str,
    device: ActingDevice,
    samples: usize,
) -> Result<Row> {
    let cfg = AgentConfig::paper(algo)?;
    let mut agent = Agent::new(be, cfg, OBS, ACT, 1, 1, 1);
    let mut acting = Acting::new(be, &agent, 0, device);
    let mut t = 0u64;
    let act_s = median_time(
        || {
            t += 1;
            let obs = [(t as f64 * 0.1).sin(), (t as f64 * 0.1).cos(), 0.3];
            std::hint::black_box(acting.act(be, &mut agent, &obs, false));
        },
        || {},
        samples,
        0.3,
    );
    let refresh_s = median_time(|| acting.refresh(be, &agent), sync, samples, 0.3);
    Ok(Row {
        algo: algo.into(),
        train: label.into(),
        acting: match acting {
            Acting::Train(_) => label.into(),
            Acting::Host(..) => "cpu (f32)".into(),
        },
        act_ms: act_s * 1e3,
        refresh_ms: refresh_s * 1e3,
    })
}

/// RSAC and SAC acting, trained on the CPU backend and on every adapter (software ones too:
/// one action is small), with the actor on the training backend and on the CPU.
pub fn run(samples: usize) -> Result<Vec<Row>> {
    let gpus: Vec<GpuBackend> = device::adapters()
        .iter()
        .filter(|a| a.get_info().backend != wgpu::Backend::Gl)
        .filter_map(|a| GpuBackend::new(a).map_err(|e| eprintln!("skipping adapter: {e}")).ok())
        .collect();
    let cpu = CpuBackend::<f32>::new();
    let mut rows = Vec::new();
    for algo in ["rsac", "sac"] {
        rows.push(time_acting(&cpu, &|| {}, "cpu (f32)", algo, ActingDevice::Train, samples)?);
        for g in &gpus {
            let label = format!("{} ({:?})", g.adapter_info().name, g.adapter_info().backend);
            rows.push(time_acting(g, &|| g.sync(), &label, algo, ActingDevice::Train, samples)?);
            rows.push(time_acting(g, &|| g.sync(), &label, algo, ActingDevice::Cpu, samples)?);
        }
    }
    Ok(rows)
}

pub fn table(rows: &[Row]) -> String {
    let mut s = String::from(
        "One exploring action (state carried) and one refresh of the acting copy; medians. Actor: RSAC LSTM 2x256 + MLP 256x256, SAC MLP 256x256\n",
    );
    let cells: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            vec![
                r.algo.to_string(),
                r.train.clone(),
                r.acting.clone(),
                format!("{:.3}", r.act_ms),
                format!("{:.3}", r.refresh_ms),
            ]
        })
        .collect();
    s += &super::markdown_table(&["algo", "training on", "acting on", "ms/action", "refresh ms"], &cells, &[0, 1, 2]);
    s
}
