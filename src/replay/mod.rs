//! Replay: whole episodes for the recurrent agents (padded, masked), single transitions for
//! the MLP agents. Both hand the update the same time-major [`Batch`]: a transition batch is a
//! batch of length-1 sequences (`o`, `o'`).

use crate::nn::HostRng;

/// A sampled batch, time-major, host memory.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    /// Steps in the batch (the longest episode; 1 for transitions).
    pub t: usize,
    pub b: usize,
    /// `[T+1, B, obs]`: o_1 … o_{L+1} per sequence, zero-padded.
    pub obs: Vec<f32>,
    /// `[T, B, act]`
    pub act: Vec<f32>,
    /// `[T, B]`
    pub rew: Vec<f32>,
    /// `[T, B]`: 1 where the step ended in a true terminal state (no bootstrap).
    pub done: Vec<f32>,
    /// `[T, B]`: 1 on valid steps, 0 on padding.
    pub mask: Vec<f32>,
}

/// How episodes are drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EpisodeSampling {
    /// Every stored episode equally likely (the paper's text).
    Uniform,
    /// Probability proportional to length (the reference code).
    Length,
}

struct Episode {
    obs: Vec<f32>,
    act: Vec<f32>,
    rew: Vec<f32>,
    done: Vec<f32>,
}

impl Episode {
    fn len(&self) -> usize {
        self.rew.len()
    }
}

/// Whole episodes, FIFO, capacity counted in episodes.
pub struct EpisodeBuffer {
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    episodes: Vec<Episode>,
    next: usize,
    open: Option<Episode>,
    pub sampling: EpisodeSampling,
}

impl EpisodeBuffer {
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize, sampling: EpisodeSampling) -> Self {
        EpisodeBuffer { capacity, obs_dim, act_dim, episodes: Vec::new(), next: 0, open: None, sampling }
    }

    pub fn episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Add one transition of the running episode; `end` closes it (terminal or truncated),
    /// storing `next_obs` as its last observation.
    pub fn push(&mut self, obs: &[f32], act: &[f32], rew: f32, next_obs: &[f32], terminal: bool, end: bool) {
        let ep = self.open.get_or_insert_with(|| Episode { obs: obs.to_vec(), act: vec![], rew: vec![], done: vec![] });
        ep.act.extend_from_slice(act);
        ep.rew.push(rew);
        ep.done.push(terminal as u8 as f32);
        ep.obs.extend_from_slice(next_obs);
        if end {
            let ep = self.open.take().unwrap();
            if self.episodes.len() < self.capacity {
                self.episodes.push(ep);
            } else {
                self.episodes[self.next] = ep;
            }
            self.next = (self.next + 1) % self.capacity;
        }
    }

    /// `b` episodes drawn with replacement, padded to the longest.
    pub fn sample(&self, b: usize, rng: &mut HostRng) -> Batch {
        assert!(!self.episodes.is_empty(), "sampling from an empty episode buffer");
        let total: usize = self.episodes.iter().map(|e| e.len()).sum();
        let picks: Vec<&Episode> = (0..b)
            .map(|_| match self.sampling {
                EpisodeSampling::Uniform => &self.episodes[(rng.next_u32() as usize) % self.episodes.len()],
                EpisodeSampling::Length => {
                    let mut k = (rng.unit() * total as f64) as usize;
                    let mut chosen = &self.episodes[self.episodes.len() - 1];
                    for e in &self.episodes {
                        if k < e.len() {
                            chosen = e;
                            break;
                        }
                        k -= e.len();
                    }
                    chosen
                }
            })
            .collect();
        let t = picks.iter().map(|e| e.len()).max().unwrap();
        let (od, ad) = (self.obs_dim, self.act_dim);
        let mut batch = Batch {
            t,
            b,
            obs: vec![0.0; (t + 1) * b * od],
            act: vec![0.0; t * b * ad],
            rew: vec![0.0; t * b],
            done: vec![0.0; t * b],
            mask: vec![0.0; t * b],
        };
        for (j, e) in picks.iter().enumerate() {
            for s in 0..=e.len() {
                batch.obs[(s * b + j) * od..][..od].copy_from_slice(&e.obs[s * od..][..od]);
            }
            for s in 0..e.len() {
                batch.act[(s * b + j) * ad..][..ad].copy_from_slice(&e.act[s * ad..][..ad]);
                batch.rew[s * b + j] = e.rew[s];
                batch.done[s * b + j] = e.done[s];
                batch.mask[s * b + j] = 1.0;
            }
        }
        batch
    }
}

/// Single transitions, circular (the MLP agents' 1e6-transition buffer).
pub struct TransitionBuffer {
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    act: Vec<f32>,
    rew: Vec<f32>,
    done: Vec<f32>,
    len: usize,
    next: usize,
}

impl TransitionBuffer {
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize) -> Self {
        TransitionBuffer {
            capacity,
            obs_dim,
            act_dim,
            obs: Vec::new(),
            next_obs: Vec::new(),
            act: Vec::new(),
            rew: Vec::new(),
            done: Vec::new(),
            len: 0,
            next: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn push(&mut self, obs: &[f32], act: &[f32], rew: f32, next_obs: &[f32], terminal: bool) {
        let (od, ad) = (self.obs_dim, self.act_dim);
        if self.len < self.capacity {
            self.obs.extend_from_slice(obs);
            self.next_obs.extend_from_slice(next_obs);
            self.act.extend_from_slice(act);
            self.rew.push(rew);
            self.done.push(terminal as u8 as f32);
            self.len += 1;
        } else {
            let i = self.next;
            self.obs[i * od..][..od].copy_from_slice(obs);
            self.next_obs[i * od..][..od].copy_from_slice(next_obs);
            self.act[i * ad..][..ad].copy_from_slice(act);
            self.rew[i] = rew;
            self.done[i] = terminal as u8 as f32;
        }
        self.next = (self.next + 1) % self.capacity;
    }

    /// `b` transitions uniformly with replacement, as a batch of length-1 sequences.
    pub fn sample(&self, b: usize, rng: &mut HostRng) -> Batch {
        assert!(self.len > 0, "sampling from an empty transition buffer");
        let (od, ad) = (self.obs_dim, self.act_dim);
        let mut batch = Batch {
            t: 1,
            b,
            obs: vec![0.0; 2 * b * od],
            act: vec![0.0; b * ad],
            rew: vec![0.0; b],
            done: vec![0.0; b],
            mask: vec![1.0; b],
        };
        for j in 0..b {
            let i = (rng.next_u32() as usize) % self.len;
            batch.obs[j * od..][..od].copy_from_slice(&self.obs[i * od..][..od]);
            batch.obs[(b + j) * od..][..od].copy_from_slice(&self.next_obs[i * od..][..od]);
            batch.act[j * ad..][..ad].copy_from_slice(&self.act[i * ad..][..ad]);
            batch.rew[j] = self.rew[i];
            batch.done[j] = self.done[i];
        }
        batch
    }
}

impl EpisodeBuffer {
    /// Save the stored episodes and the running one (checkpoints may fall inside an episode).
    pub fn save(&self, path: &std::path::Path) -> anyhow::Result<()> {
        let cat = |f: &dyn Fn(&Episode) -> &Vec<f32>| {
            self.episodes.iter().flat_map(|e| f(e).iter().map(|&x| x as f64)).collect::<Vec<f64>>()
        };
        let lens: Vec<f64> = self.episodes.iter().map(|e| e.len() as f64).collect();
        let meta = std::collections::BTreeMap::from([("next".to_string(), self.next.to_string())]);
        let mut arrays = vec![
            ("lengths", lens),
            ("obs", cat(&|e| &e.obs)),
            ("act", cat(&|e| &e.act)),
            ("rew", cat(&|e| &e.rew)),
            ("done", cat(&|e| &e.done)),
        ];
        if let Some(o) = &self.open {
            let f = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
            arrays.extend([
                ("open_obs", f(&o.obs)),
                ("open_act", f(&o.act)),
                ("open_rew", f(&o.rew)),
                ("open_done", f(&o.done)),
            ]);
        }
        crate::store::write_arrays(path, &arrays, meta)
    }

    pub fn load(&mut self, path: &std::path::Path) -> anyhow::Result<()> {
        let (a, meta) = crate::store::read_arrays(path)?;
        let get = |k: &str| a.get(k).ok_or_else(|| anyhow::anyhow!("{}: missing {k}", path.display()));
        let (lens, obs, act, rew, done) = (get("lengths")?, get("obs")?, get("act")?, get("rew")?, get("done")?);
        let (od, ad) = (self.obs_dim, self.act_dim);
        let (mut po, mut pa, mut pr) = (0, 0, 0);
        self.episodes.clear();
        for &l in lens {
            let l = l as usize;
            let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
            anyhow::ensure!(
                po + (l + 1) * od <= obs.len() && pr + l <= rew.len(),
                "{}: truncated replay data",
                path.display()
            );
            self.episodes.push(Episode {
                obs: f(&obs[po..po + (l + 1) * od]),
                act: f(&act[pa..pa + l * ad]),
                rew: f(&rew[pr..pr + l]),
                done: f(&done[pr..pr + l]),
            });
            po += (l + 1) * od;
            pa += l * ad;
            pr += l;
        }
        self.next = meta.get("next").and_then(|s| s.parse().ok()).unwrap_or(0);
        let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        self.open = match (a.get("open_obs"), a.get("open_act"), a.get("open_rew"), a.get("open_done")) {
            (Some(o), Some(ac), Some(r), Some(d)) => {
                anyhow::ensure!(
                    o.len() == (r.len() + 1) * od && ac.len() == r.len() * ad && d.len() == r.len(),
                    "{}: inconsistent open episode",
                    path.display()
                );
                Some(Episode { obs: f(o), act: f(ac), rew: f(r), done: f(d) })
            }
            _ => None,
        };
        Ok(())
    }
}

impl TransitionBuffer {
    pub fn save(&self, path: &std::path::Path) -> anyhow::Result<()> {
        let f = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
        let meta = std::collections::BTreeMap::from([
            ("next".to_string(), self.next.to_string()),
            ("len".to_string(), self.len.to_string()),
        ]);
        crate::store::write_arrays(
            path,
            &[
                ("obs", f(&self.obs)),
                ("next_obs", f(&self.next_obs)),
                ("act", f(&self.act)),
                ("rew", f(&self.rew)),
                ("done", f(&self.done)),
            ],
            meta,
        )
    }

    pub fn load(&mut self, path: &std::path::Path) -> anyhow::Result<()> {
        let (a, meta) = crate::store::read_arrays(path)?;
        let get = |k: &str| -> anyhow::Result<Vec<f32>> {
            Ok(a.get(k)
                .ok_or_else(|| anyhow::anyhow!("{}: missing {k}", path.display()))?
                .iter()
                .map(|&x| x as f32)
                .collect())
        };
        self.obs = get("obs")?;
        self.next_obs = get("next_obs")?;
        self.act = get("act")?;
        self.rew = get("rew")?;
        self.done = get("done")?;
        let num = |k: &str| {
            meta.get(k)
                .and_then(|s| s.parse::<usize>().ok())
                .ok_or_else(|| anyhow::anyhow!("{}: missing {k}", path.display()))
        };
        self.next = num("next")?;
        self.len = num("len")?;
        anyhow::ensure!(
            self.rew.len() == self.len && self.obs.len() == self.len * self.obs_dim,
            "{}: inconsistent replay data",
            path.display()
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episodes_are_padded_and_masked() {
        let mut buf = EpisodeBuffer::new(3, 1, 1, EpisodeSampling::Uniform);
        for (len, base) in [(3usize, 10.0f32), (1, 20.0)] {
            for s in 0..len {
                let o = [base + s as f32];
                buf.push(&o, &[s as f32], 1.0, &[base + s as f32 + 1.0], s + 1 == len && base == 20.0, s + 1 == len);
            }
        }
        let mut rng = HostRng::new(1);
        let b = buf.sample(8, &mut rng);
        assert!(b.t == 3 || b.t == 1);
        for j in 0..8 {
            let first = b.obs[j];
            let len = if first == 10.0 { 3 } else { 1 };
            for s in 0..b.t {
                assert_eq!(b.mask[s * 8 + j], if s < len { 1.0 } else { 0.0 });
            }
            assert_eq!(b.obs[len * 8 + j], first + len as f32, "last observation stored");
            if first == 20.0 {
                assert_eq!(b.done[j], 1.0);
            }
        }
        // FIFO capacity
        for _ in 0..5 {
            buf.push(&[0.0], &[0.0], 0.0, &[0.0], false, true);
        }
        assert_eq!(buf.episodes(), 3);
    }
}
