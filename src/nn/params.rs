//! Parameter sets: every tensor of a network in one flat buffer (values), with a gradient buffer
//! and Adam's two moment buffers of the same layout. Layers see named views; Adam, polyak
//! averaging and gradient norms see one flat vector each (one dispatch).
//!
//! Names follow PyTorch (`weight_ih_l0`, `0.weight`, ...) so a set saved as safetensors loads
//! into `torch.nn` modules. A leading module dimension `M` holds M independent copies (e.g. Q1
//! and Q2); `save_module` writes one of them with PyTorch's shapes.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};

use crate::backend::{AdamStep, Backend, Scalar, TensorView};

#[derive(Clone, Debug)]
pub struct Entry {
    pub name: String,
    /// Element offset inside the flat buffers.
    pub offset: usize,
    /// Full shape, module dimension first.
    pub shape: Vec<usize>,
}

impl Entry {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Collects parameter shapes and their initial values before the buffers are allocated.
#[derive(Default)]
pub struct ParamsBuilder {
    entries: Vec<Entry>,
    init: Vec<f64>,
}

impl ParamsBuilder {
    pub fn new() -> Self {
        Self::default()
    }
    /// Add a tensor of `shape` with values from `init` (row-major). Offsets are kept multiples
    /// of 4 so GPU kernels can use vec4 loads.
    pub fn add(&mut self, name: impl Into<String>, shape: &[usize], init: impl FnMut() -> f64) -> &mut Self {
        let name = name.into();
        assert!(!self.entries.iter().any(|e| e.name == name), "duplicate parameter {name}");
        while !self.init.len().is_multiple_of(4) {
            self.init.push(0.0);
        }
        let n: usize = shape.iter().product();
        self.entries.push(Entry { name, offset: self.init.len(), shape: shape.to_vec() });
        self.init.extend(std::iter::repeat_with(init).take(n));
        self
    }
    /// Stack builders of one layout along the module dimension (one builder per seed): entry
    /// `e` of the result holds every part's modules of `e`, part after part, so module
    /// `g·c + k` is module `k` of part `g`.
    pub fn stack(parts: Vec<ParamsBuilder>) -> ParamsBuilder {
        let mut out = ParamsBuilder::new();
        for (i, e) in parts[0].entries.iter().enumerate() {
            let mut data = Vec::with_capacity(e.len() * parts.len());
            for p in &parts {
                let pe = &p.entries[i];
                assert!(pe.name == e.name && pe.shape == e.shape, "stacking parameter sets of different layouts");
                data.extend_from_slice(&p.init[pe.offset..pe.offset + pe.len()]);
            }
            let mut shape = e.shape.clone();
            shape[0] *= parts.len();
            let mut it = data.into_iter();
            out.add(e.name.clone(), &shape, || it.next().unwrap());
        }
        out
    }

    pub fn build<B: Backend>(self, be: &B) -> Params<B> {
        let n = self.init.len().max(1);
        let mut host: Vec<B::Elem> = self.init.iter().map(|&x| B::Elem::from_f64(x)).collect();
        host.resize(n, B::Elem::ZERO);
        Params {
            values: be.from_host(&host, &[n]),
            grads: be.zeros(&[n]),
            m: be.zeros(&[n]),
            v: be.zeros(&[n]),
            entries: self.entries,
            step: 0,
        }
    }
}

pub struct Params<B: Backend> {
    pub values: B::Tensor,
    pub grads: B::Tensor,
    pub m: B::Tensor,
    pub v: B::Tensor,
    pub entries: Vec<Entry>,
    /// Adam steps taken.
    pub step: u32,
}

/// Gradient-norm clipping of a parameter set that holds `groups` seeds' networks (every
/// entry's modules split into equal groups): one norm per group, so each seed is clipped as its
/// one-seed run would be. Device scratch for sets of up to `entries` entries.
pub struct Clip<B: Backend> {
    pub max_norm: f32,
    pub groups: usize,
    /// `[entries, groups]` sums of squares per entry, and their total per group.
    parts: B::Tensor,
    norms: B::Tensor,
}

impl<B: Backend> Clip<B> {
    pub fn new(be: &B, max_norm: f32, groups: usize, entries: usize) -> Self {
        Clip { max_norm, groups, parts: be.zeros(&[entries.max(1) * groups]), norms: be.zeros(&[groups]) }
    }
}

impl<B: Backend> Params<B> {
    pub fn entry(&self, name: &str) -> &Entry {
        self.entries.iter().find(|e| e.name == name).unwrap_or_else(|| panic!("no parameter named {name}"))
    }
    pub fn value(&self, name: &str) -> B::Tensor {
        let e = self.entry(name);
        self.values.sub(e.offset, &e.shape)
    }
    pub fn grad(&self, name: &str) -> B::Tensor {
        let e = self.entry(name);
        self.grads.sub(e.offset, &e.shape)
    }
    /// Total elements (including alignment padding).
    pub fn len(&self) -> usize {
        self.values.len()
    }
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
    pub fn zero_grads(&self, be: &B) {
        be.fill(&self.grads, 0.0);
    }
    /// One Adam step on all parameters (PyTorch defaults: betas 0.9/0.999, eps 1e-8), with
    /// optional gradient-norm clipping on the device first (see [`Clip`]).
    pub fn adam(&mut self, be: &B, lr: f32, clip: Option<&Clip<B>>) {
        if let Some(c) = clip {
            // per entry and group (a contiguous [groups, L] view of the entry), then summed
            let (e, g) = (self.entries.len(), c.groups);
            assert!(e * g <= c.parts.len(), "clip scratch for {} entries, the set has {e}", c.parts.len() / g);
            let parts = c.parts.sub(0, &[e * g]);
            for (j, en) in self.entries.iter().enumerate() {
                be.sum_squares(&self.grads.sub(en.offset, &[en.len()]), &parts.sub(j * g, &[g]));
            }
            be.sum_rows(&parts.reshape(&[1, e, g]), None, &c.norms.reshape(&[1, g]), false, false);
            for en in &self.entries {
                be.clip_by_norm(&self.grads.sub(en.offset, &[en.len()]), &c.norms, c.max_norm);
            }
        }
        self.step += 1;
        be.adam(&self.values, &self.grads, &self.m, &self.v, AdamStep::new(lr, self.step));
    }
    /// `self = rho·self + (1−rho)·source` (targets; same layout required).
    pub fn polyak_from(&self, be: &B, source: &Params<B>, rho: f32) {
        assert_eq!(self.values.len(), source.values.len(), "polyak between different layouts");
        be.polyak(&self.values, &source.values, rho);
    }
    /// Zeroed values (and optimizer state) of layout `entries`, `len` elements in all.
    pub fn zeros_like(be: &B, entries: &[Entry], len: usize) -> Params<B> {
        Params {
            values: be.zeros(&[len]),
            grads: be.zeros(&[len]),
            m: be.zeros(&[len]),
            v: be.zeros(&[len]),
            entries: entries.to_vec(),
            step: 0,
        }
    }
    /// A copy of the values with the same layout (targets start as copies).
    pub fn clone_values(&self, be: &B) -> Params<B> {
        let p = Params::zeros_like(be, &self.entries, self.values.len());
        be.copy(&self.values, &p.values);
        p
    }
    /// The layout of one of `groups` equal groups of modules (one seed's networks of a set
    /// stacked with [`ParamsBuilder::stack`]): every entry with `shape[0] / groups` modules,
    /// offsets as a builder lays them out; and the flat length.
    pub fn group_layout(&self, groups: usize) -> (Vec<Entry>, usize) {
        let mut off = 0usize;
        let mut out = Vec::with_capacity(self.entries.len());
        for e in &self.entries {
            off = off.next_multiple_of(4);
            assert!(e.shape[0].is_multiple_of(groups), "{}: {} modules in {groups} groups", e.name, e.shape[0]);
            let mut shape = e.shape.clone();
            shape[0] /= groups;
            let le = Entry { name: e.name.clone(), offset: off, shape };
            off += le.len();
            out.push(le);
        }
        (out, off.max(1))
    }

    /// Group `g`'s part of a flat buffer of this set (values, gradients or a moment, on the
    /// host), in the group layout (zeros in the alignment gaps).
    pub fn group_slice(&self, all: &[f64], g: usize, groups: usize) -> Vec<f64> {
        let (layout, len) = self.group_layout(groups);
        let mut out = vec![0.0; len];
        for (e, le) in self.entries.iter().zip(&layout) {
            let per = le.len();
            out[le.offset..le.offset + per].copy_from_slice(&all[e.offset + g * per..e.offset + (g + 1) * per]);
        }
        out
    }

    /// Group `g`'s values, Adam moments (group layout, f64).
    pub fn group_to_host(&self, be: &B, g: usize, groups: usize) -> [Vec<f64>; 3] {
        let f = |t: &B::Tensor| be.read(t).into_iter().map(|x| x.to_f64()).collect::<Vec<f64>>();
        [&self.values, &self.m, &self.v].map(|t| self.group_slice(&f(t), g, groups))
    }

    /// Overwrite group `g`'s values and Adam moments with `data` (group layout).
    pub fn group_from_host(&self, be: &B, g: usize, groups: usize, data: [&[f64]; 3]) {
        let (layout, _) = self.group_layout(groups);
        for (t, src) in [&self.values, &self.m, &self.v].into_iter().zip(data) {
            for (e, le) in self.entries.iter().zip(&layout) {
                let per = le.len();
                let v: Vec<B::Elem> = src[le.offset..le.offset + per].iter().map(|&x| B::Elem::from_f64(x)).collect();
                be.write(&t.sub(e.offset + g * per, &[per]), &v);
            }
        }
    }

    /// Copy group `g`'s values into `dst`, a set of the group layout on the same backend.
    pub fn copy_group_into(&self, be: &B, g: usize, dst: &Params<B>) {
        for (e, le) in self.entries.iter().zip(&dst.entries) {
            let per = le.len();
            be.copy(&self.values.sub(e.offset + g * per, &[per]), &dst.values.sub(le.offset, &[per]));
        }
    }

    /// Every parameter read back as f64, by name (full shape).
    pub fn to_host(&self, be: &B) -> BTreeMap<String, (Vec<usize>, Vec<f64>)> {
        let all: Vec<f64> = be.read(&self.values).into_iter().map(|x| x.to_f64()).collect();
        self.entries
            .iter()
            .map(|e| (e.name.clone(), (e.shape.clone(), all[e.offset..e.offset + e.len()].to_vec())))
            .collect()
    }
    /// Gradients read back as f64, by name.
    pub fn grads_to_host(&self, be: &B) -> BTreeMap<String, Vec<f64>> {
        let all: Vec<f64> = be.read(&self.grads).into_iter().map(|x| x.to_f64()).collect();
        self.entries.iter().map(|e| (e.name.clone(), all[e.offset..e.offset + e.len()].to_vec())).collect()
    }
    /// Overwrite module `module` of parameter `name` with `data` (PyTorch shape, row-major).
    pub fn set_module(&self, be: &B, name: &str, module: usize, data: &[f64]) -> Result<()> {
        let e = self.entry(name);
        let per = e.len() / e.shape[0];
        if data.len() != per {
            bail!("parameter {name}: got {} values, module holds {per} ({:?})", data.len(), &e.shape[1..]);
        }
        let v: Vec<B::Elem> = data.iter().map(|&x| B::Elem::from_f64(x)).collect();
        be.write(&self.values.sub(e.offset + module * per, &[per]), &v);
        Ok(())
    }

    /// Save module `module` of every parameter (names prefixed with `prefix`) as f32
    /// safetensors, with PyTorch's shapes (the module dimension dropped).
    pub fn save_module(&self, be: &B, module: usize, prefix: &str, path: &Path) -> Result<()> {
        let host = self.to_host(be);
        let mut bufs: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        for (name, (shape, data)) in &host {
            let per = data.len() / shape[0];
            let bytes: Vec<u8> =
                data[module * per..(module + 1) * per].iter().flat_map(|&x| (x as f32).to_le_bytes()).collect();
            bufs.push((format!("{prefix}{name}"), shape[1..].to_vec(), bytes));
        }
        let views: Vec<(String, safetensors::tensor::TensorView)> = bufs
            .iter()
            .map(|(n, s, b)| {
                Ok((n.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)?))
            })
            .collect::<Result<_, safetensors::SafeTensorError>>()?;
        let tmp = path.with_extension("safetensors.tmp");
        if let Err(e) = safetensors::serialize_to_file(views, None, &tmp) {
            let _ = std::fs::remove_file(&tmp);
            return Err(crate::store::write_error(&tmp, e));
        }
        std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
        Ok(())
    }

    /// Load module `module` of every parameter from a safetensors file written by
    /// [`Params::save_module`] or by PyTorch (f32 or f64). Missing names or wrong shapes are errors
    /// that name the tensor.
    pub fn load_module(&self, be: &B, module: usize, prefix: &str, path: &Path) -> Result<()> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| anyhow!("{} is not a valid safetensors file: {e}", path.display()))?;
        for e in &self.entries {
            let key = format!("{prefix}{}", e.name);
            let t = st.tensor(&key).map_err(|_| anyhow!("{}: missing tensor {key}", path.display()))?;
            if t.shape() != &e.shape[1..] {
                bail!("{}: tensor {key} has shape {:?}, expected {:?}", path.display(), t.shape(), &e.shape[1..]);
            }
            self.set_module(be, &e.name, module, &tensor_f64(&t)?)?;
        }
        Ok(())
    }
}

/// A safetensors tensor as f64 values (F32 or F64 only).
pub fn tensor_f64(t: &safetensors::tensor::TensorView) -> Result<Vec<f64>> {
    Ok(match t.dtype() {
        safetensors::Dtype::F64 => {
            t.data().chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()
        }
        safetensors::Dtype::F32 => {
            t.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect()
        }
        d => bail!("unsupported dtype {d:?}"),
    })
}
