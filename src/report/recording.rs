//! Evaluation recordings (`rocp-gpu eval --record`, format in `src/train/eval.rs`) read back into
//! episodes, for the trajectory and memory pictures.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, Result};
use rocp_envs::{EpisodeRecord, Info};

/// One recorded step.
#[derive(Clone, Debug, Default)]
pub struct RecStep {
    pub obs: Vec<f64>,
    pub action: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub success: bool,
    pub state: Vec<f64>,
    /// Summarizer hidden and cell states per layer, after reading `obs` (empty for MLP agents;
    /// `c` layers empty for GRU and VRNN).
    pub h: Vec<Vec<f64>>,
    pub c: Vec<Vec<f64>>,
    pub final_pos: Option<[f64; 2]>,
    pub next_obs: Option<Vec<f64>>,
    pub next_state: Option<Vec<f64>>,
}

#[derive(Clone, Debug)]
pub struct RecEpisode {
    pub index: usize,
    pub steps: Vec<RecStep>,
}

impl RecEpisode {
    /// The episode ended in the recording (a recording cut off mid-episode has no end).
    pub fn ended(&self) -> bool {
        self.steps.last().is_some_and(|s| s.terminated || s.truncated)
    }

    pub fn episode_return(&self) -> f64 {
        self.steps.iter().map(|s| s.reward).sum()
    }

    pub fn success(&self) -> bool {
        self.steps.iter().any(|s| s.success)
    }

    /// push-r-bump: the case (state `case`), if the state names it.
    pub fn case(&self, state_names: &[String]) -> Option<i64> {
        let i = state_names.iter().position(|n| n == "case")?;
        self.steps.first().and_then(|s| s.state.get(i)).map(|c| c.round() as i64)
    }

    /// push-r-bump: the first step at which the finger touches each bump, in order (the contact
    /// events the paper marks on its memory figure), as (step, bump number 1 or 2).
    pub fn first_touches(&self, env: &str) -> Vec<(usize, usize)> {
        if env != "push-r-bump" {
            return Vec::new();
        }
        let mut first = [None; 2];
        for (k, s) in self.steps.iter().enumerate() {
            let Some(scene) = rocp_envs::bumps::Scene::from_state(&s.state) else { break };
            for (i, t) in scene.touching().into_iter().enumerate() {
                if t && first[i].is_none() {
                    first[i] = Some(k);
                }
            }
        }
        let mut out: Vec<(usize, usize)> = (0..2).filter_map(|i| first[i].map(|k| (k, i + 1))).collect();
        out.sort();
        out
    }

    /// As envs' [`EpisodeRecord`], for its pictures, and whether the final state was recorded
    /// (older recordings and cut-off episodes lack it: the last state is then repeated).
    pub fn to_record(&self, env: &str) -> (EpisodeRecord, bool) {
        let mut rec = EpisodeRecord::default();
        let has_success = has_success(env);
        for s in &self.steps {
            rec.obs.push(s.obs.clone());
            rec.states.push(s.state.clone());
            rec.actions.push(s.action.clone());
            rec.rewards.push(s.reward);
            rec.infos.push(Info { success: has_success.then_some(s.success), final_pos: s.final_pos });
            rec.episode_return += s.reward;
        }
        let last = self.steps.last();
        let (next_obs, next_state) = (last.and_then(|s| s.next_obs.clone()), last.and_then(|s| s.next_state.clone()));
        let whole = next_obs.is_some() && next_state.is_some();
        rec.obs.push(next_obs.or_else(|| last.map(|s| s.obs.clone())).unwrap_or_default());
        rec.states.push(next_state.or_else(|| last.map(|s| s.state.clone())).unwrap_or_default());
        rec.terminated = last.is_some_and(|s| s.terminated);
        rec.truncated = last.is_some_and(|s| s.truncated);
        rec.success = has_success.then(|| self.success());
        (rec, whole)
    }
}

/// Whether the env's episodes succeed or not (push-r-bump's right push): recordings carry a
/// `success` flag for every env, meaningful for this one only.
pub fn has_success(env: &str) -> bool {
    env == "push-r-bump"
}

#[derive(Clone, Debug)]
pub struct Recording {
    pub path: PathBuf,
    pub env: String,
    pub algo: String,
    pub checkpoint_step: Option<u64>,
    pub state_names: Vec<String>,
    pub episodes: Vec<RecEpisode>,
    /// The file ended cleanly.
    pub complete: bool,
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array().map(|a| a.iter().filter_map(|x| x.as_f64()).collect()).unwrap_or_default()
}

fn layers(v: &serde_json::Value) -> Vec<Vec<f64>> {
    v.as_array().map(|a| a.iter().map(floats).collect()).unwrap_or_default()
}

/// Read a recording; a file cut off by a killed process yields its complete chunks.
pub fn read(path: &Path) -> Result<Recording> {
    let meta = crate::metrics::metadata_named(path, "eval")?;
    let bytes = std::fs::read(path).map_err(|e| anyhow!("reading {}: {e}", path.display()))?;
    let stream =
        mcap::MessageStream::new(&bytes).map_err(|e| anyhow!("{} is not an MCAP file: {e}", path.display()))?;
    let mut episodes: Vec<RecEpisode> = Vec::new();
    let mut complete = true;
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(_) => {
                complete = false;
                break;
            }
        };
        if m.channel.topic != "/eval/step" {
            continue;
        }
        let v: serde_json::Value = serde_json::from_slice(&m.data)
            .map_err(|e| anyhow!("{}: a /eval/step message is not JSON: {e}", path.display()))?;
        let ep =
            v["episode"].as_u64().ok_or_else(|| anyhow!("{}: a step without an episode", path.display()))? as usize;
        let b = |k: &str| v[k].as_bool().unwrap_or(false);
        let fp = floats(&v["final_pos"]);
        let step = RecStep {
            obs: floats(&v["obs"]),
            action: floats(&v["action"]),
            reward: v["reward"].as_f64().unwrap_or(0.0),
            terminated: b("terminated"),
            truncated: b("truncated"),
            success: b("success"),
            state: floats(&v["state"]),
            h: layers(&v["h"]),
            c: layers(&v["c"]),
            final_pos: (fp.len() == 2).then(|| [fp[0], fp[1]]),
            next_obs: v.get("next_obs").map(floats),
            next_state: v.get("next_state").map(floats),
        };
        match episodes.last_mut() {
            Some(e) if e.index == ep => e.steps.push(step),
            _ => episodes.push(RecEpisode { index: ep, steps: vec![step] }),
        }
    }
    let env = meta.get("env").cloned().ok_or_else(|| anyhow!("{}: the recording names no env", path.display()))?;
    Ok(Recording {
        path: path.to_path_buf(),
        env,
        algo: meta.get("algo").cloned().unwrap_or_default(),
        checkpoint_step: meta.get("checkpoint_step").and_then(|s| s.parse().ok()),
        state_names: meta
            .get("state_names")
            .map(|s| s.split(',').map(String::from).filter(|s| !s.is_empty()).collect())
            .unwrap_or_default(),
        episodes,
        complete,
    })
}

/// The episodes to draw: for push-r-bump the first of each case (the paper's one trajectory
/// per case), otherwise the first `max`.
pub fn pick_episodes(rec: &Recording, max: usize) -> Vec<&RecEpisode> {
    if rec.env == "push-r-bump" {
        let mut seen = std::collections::BTreeSet::new();
        let mut out: Vec<&RecEpisode> =
            rec.episodes.iter().filter(|e| seen.insert(e.case(&rec.state_names))).take(max.max(3)).collect();
        out.sort_by_key(|e| e.case(&rec.state_names));
        out
    } else {
        rec.episodes.iter().take(max).collect()
    }
}

/// The memory states of `layer` along an episode: the cell state where the summarizer has one
/// (LSTM), else the hidden state. `None` if the layer is not recorded.
pub fn memory(ep: &RecEpisode, layer: usize) -> Option<(Vec<Vec<f64>>, &'static str)> {
    let first = ep.steps.first()?;
    let use_c = first.c.get(layer).is_some_and(|c| !c.is_empty());
    let pick = |s: &RecStep| if use_c { s.c.get(layer).cloned() } else { s.h.get(layer).cloned() };
    let states: Option<Vec<Vec<f64>>> = ep.steps.iter().map(pick).collect();
    let states = states.filter(|s| s.iter().all(|v| !v.is_empty() && v.len() == s[0].len()))?;
    Some((states, if use_c { "cell state c" } else { "hidden state h" }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rocp_envs::bumps::{PushRBump, Scene};

    #[test]
    fn first_touches_are_the_first_contact_with_each_bump() {
        let spec = rocp_envs::registry().iter().find(|s| s.id == "push-r-bump").unwrap();
        let mut pol = rocp_envs::scripted_policy("push-r-bump").unwrap();
        for case in 1..=3 {
            let mut env = PushRBump::new(spec, 0);
            env.force_case(Some(case));
            let rec = rocp_envs::run_episode(&mut env, pol.as_mut(), Some(0)).unwrap();
            let steps = rec.states.iter().map(|s| RecStep { state: s.clone(), ..Default::default() }).collect();
            let ep = RecEpisode { index: 0, steps };
            let touches = ep.first_touches("push-r-bump");
            // The scripted scan locates both bumps (by touching them) before it pushes.
            assert_eq!(
                touches.iter().map(|t| t.1).collect::<std::collections::BTreeSet<_>>().len(),
                2,
                "case {case}: {touches:?}"
            );
            assert!(touches[0].0 <= touches[1].0, "in order: {touches:?}");
            for &(k, b) in &touches {
                let touching = |k: usize| Scene::from_state(&rec.states[k]).unwrap().touching()[b - 1];
                assert!(touching(k) && (0..k).all(|j| !touching(j)), "case {case}: bump {b} at step {k}");
            }
            assert!(ep.first_touches("pendulum").is_empty());
        }
    }
}
