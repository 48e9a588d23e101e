//! The wgpu backend: every op is a WGSL compute kernel (`shaders/*.wgsl`, one file per family).
//!
//! How work flows:
//! - ops *record* a dispatch (pipeline, cached bind group, immediate parameters) into a pending
//!   list; nothing reaches the GPU until a result is needed (`read`), new data is uploaded into
//!   a buffer (`write`) or `flush` is called. Then the whole list becomes one command encoder,
//!   one compute pass, one submission;
//! - pipelines are compiled once per (kernel, override constants) and cached; bind groups are
//!   cached per buffer set, so a training loop that reuses its tensors creates none after the
//!   first update;
//! - kernel parameters are push constants ("immediates" in wgpu 30): no uniform buffer churn.
//!
//! Kernel variants: lavapipe (a CPU) is fastest with register-blocked kernels that use no
//! workgroup memory, while real GPUs want tiled workgroup-memory kernels
//! (`../shared/docs/wgpu-lavapipe-notes.md`). [`KernelVariant`] picks per adapter; the
//! environment variable `ROCP_GEMM_KERNEL=reg|tiled` overrides it (tests run both).

mod elementwise;
mod gemm;
mod indexing;
mod losses;
mod optim;
mod random;
mod reduce;
mod rnn;

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::sync::Mutex;

use anyhow::{anyhow, bail, Result};

use super::device::describe_adapter;
use super::view::{Storage, View};
use super::{
    AdamStep, AlphaStep, Backend, Binary, Blocks, Gemm, LossShape, RnnBackward, RnnForward, RnnShape, SacGrad,
    TensorView, Unary,
};

pub use gemm::GemmVariant;

/// A kernel file with `shaders/common.wgsl` (the math every kernel uses: `is_nan`, an accurate
/// `tanh_acc`) in front of it.
macro_rules! kernel_file {
    ($f:literal) => {
        ($f, concat!(include_str!("../../../shaders/common.wgsl"), include_str!(concat!("../../../shaders/", $f))))
    };
}
/// All WGSL kernel sources, by file name, each with the common prelude (validation tests and the
/// pipeline cache).
pub const SHADERS: &[(&str, &str)] = &[
    kernel_file!("gemm.wgsl"),
    kernel_file!("elementwise.wgsl"),
    kernel_file!("indexing.wgsl"),
    kernel_file!("reduce.wgsl"),
    kernel_file!("optim.wgsl"),
    kernel_file!("random.wgsl"),
    kernel_file!("rnn.wgsl"),
    kernel_file!("losses.wgsl"),
];

/// Largest parameter block a kernel takes (bytes of push constants).
const MAX_IMMEDIATES: u32 = 128;

/// One storage buffer on the device.
#[derive(Debug)]
pub struct GpuBuf {
    buffer: wgpu::Buffer,
    id: u64,
}

/// A view into a device buffer.
pub type GpuTensor = View<Arc<GpuBuf>>;

impl Storage for Arc<GpuBuf> {
    fn same(&self, other: &Self) -> bool {
        self.id == other.id
    }
}

impl View<Arc<GpuBuf>> {
    fn off(&self) -> u32 {
        self.offset as u32
    }
}

fn no_alias(op: &str, out: &GpuTensor, inputs: &[&GpuTensor]) {
    for i in inputs {
        assert!(!out.same_storage(i), "{op}: the output shares storage with an input");
    }
}

/// A kernel: an entry point of a shader file, its binding pattern and override constants.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
struct KernelKey {
    file: &'static str,
    entry: &'static str,
    /// Bindings 0..reads are read-only storage, reads..reads+writes are read-write.
    reads: u8,
    writes: u8,
    constants: Vec<(&'static str, u32)>,
}

struct Kernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    id: u64,
}

enum Cmd {
    Dispatch { pipeline: wgpu::ComputePipeline, bind_group: wgpu::BindGroup, imm: Vec<u8>, groups: [u32; 3] },
    Copy { src: Arc<GpuBuf>, src_off: u64, dst: Arc<GpuBuf>, dst_off: u64, bytes: u64 },
}

/// Host transfers of a [`GpuBackend`] (see [`GpuBackend::transfers`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Transfers {
    pub reads: u64,
    pub writes: u64,
    pub bytes_down: u64,
    pub bytes_up: u64,
}

pub struct GpuBackend {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    limits: wgpu::Limits,
    gemm_variant: GemmVariant,
    kernels: Mutex<HashMap<KernelKey, Arc<Kernel>>>,
    bind_groups: Mutex<HashMap<(u64, Vec<u64>), wgpu::BindGroup>>,
    pending: Mutex<Vec<Cmd>>,
    next_id: AtomicU64,
    dispatches: AtomicU64,
    submits: AtomicU64,
    /// Host transfers: reads (each a full round trip), writes, and their bytes.
    transfers: Mutex<Transfers>,
    /// Bound where a kernel's layout has a slot the op does not use.
    dummy: GpuTensor,
    /// Second and third dummies, for kernels with several optional read-write slots (one
    /// buffer may not be bound to two read-write slots of one dispatch).
    dummy2: GpuTensor,
    dummy3: GpuTensor,
}

impl GpuBackend {
    /// Open a device on `adapter` with the adapter's own limits (the WebGPU defaults cap
    /// workgroups at 256 invocations and 16 KiB of shared memory).
    pub fn new(adapter: &wgpu::Adapter) -> Result<Self> {
        let info = adapter.get_info();
        let features = adapter.features();
        if !features.contains(wgpu::Features::IMMEDIATES) {
            bail!(
                "adapter {} lacks push constants (wgpu feature IMMEDIATES), which rocp-gpu's kernels need",
                describe_adapter(&info)
            );
        }
        let limits = adapter.limits();
        if limits.max_immediate_size < MAX_IMMEDIATES {
            bail!(
                "adapter {} offers {} bytes of push constants, rocp-gpu's kernels need {MAX_IMMEDIATES}",
                describe_adapter(&info),
                limits.max_immediate_size
            );
        }
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("rocp-gpu"),
            required_features: wgpu::Features::IMMEDIATES,
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| anyhow!("could not open {}: {e}", describe_adapter(&info)))?;
        let gemm_variant = GemmVariant::from_env()?.unwrap_or(if info.device_type == wgpu::DeviceType::Cpu {
            GemmVariant::Reg
        } else {
            GemmVariant::Tiled
        });
        let dummy = |id: u64| {
            let buffer = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("dummy"),
                size: 16,
                usage: wgpu::BufferUsages::STORAGE,
                mapped_at_creation: false,
            });
            View::new(Arc::new(GpuBuf { buffer, id: u64::MAX - id }), &[4])
        };
        let (dummy, dummy2, dummy3) = (dummy(0), dummy(1), dummy(2));
        Ok(GpuBackend {
            dummy,
            dummy2,
            dummy3,
            device,
            queue,
            info,
            limits,
            gemm_variant,
            kernels: Mutex::new(HashMap::new()),
            bind_groups: Mutex::new(HashMap::new()),
            pending: Mutex::new(Vec::new()),
            next_id: AtomicU64::new(1),
            dispatches: AtomicU64::new(0),
            submits: AtomicU64::new(0),
            transfers: Mutex::new(Transfers::default()),
        })
    }

    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.info
    }

    pub fn gemm_variant(&self) -> GemmVariant {
        self.gemm_variant
    }

    /// Use another GEMM kernel from now on (benchmarks and tests compare them).
    pub fn set_gemm_variant(&mut self, v: GemmVariant) {
        self.gemm_variant = v;
    }

    /// Dispatches recorded since creation (benchmarks report dispatches per unroll).
    pub fn dispatch_count(&self) -> u64 {
        self.dispatches.load(Ordering::Relaxed)
    }

    pub fn submit_count(&self) -> u64 {
        self.submits.load(Ordering::Relaxed)
    }

    /// Reads, writes and their bytes since creation (benchmarks report them per update).
    pub fn transfers(&self) -> Transfers {
        *self.transfers.lock().unwrap()
    }

    fn count_transfer(&self, read: bool, bytes: u64) {
        let mut t = self.transfers.lock().unwrap();
        if read {
            t.reads += 1;
            t.bytes_down += bytes;
        } else {
            t.writes += 1;
            t.bytes_up += bytes;
        }
    }

    fn new_id(&self) -> u64 {
        self.next_id.fetch_add(1, Ordering::Relaxed)
    }

    fn alloc(&self, len: usize) -> Arc<GpuBuf> {
        // Round up so vec4 reads at the end stay inside the buffer, and never bind 0 bytes.
        let bytes = (len.max(1).div_ceil(4) * 16) as u64;
        assert!(
            bytes <= self.limits.max_storage_buffer_binding_size,
            "tensor of {len} elements exceeds the adapter's storage binding limit of {} bytes",
            self.limits.max_storage_buffer_binding_size
        );
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: bytes,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Arc::new(GpuBuf { buffer, id: self.new_id() })
    }

    fn kernel_key(file: &'static str, entry: &'static str, reads: u8, writes: u8) -> KernelKey {
        KernelKey { file, entry, reads, writes, constants: Vec::new() }
    }

    fn kernel(&self, key: KernelKey) -> Arc<Kernel> {
        let known = self.kernels.lock().unwrap().get(&key).cloned();
        if let Some(k) = known {
            return k;
        }
        let src = SHADERS.iter().find(|(f, _)| *f == key.file).map(|(_, s)| *s).expect("known shader");
        let module = self.device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(key.file),
            source: wgpu::ShaderSource::Wgsl(src.into()),
        });
        let entries: Vec<wgpu::BindGroupLayoutEntry> = (0..(key.reads + key.writes) as u32)
            .map(|i| wgpu::BindGroupLayoutEntry {
                binding: i,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: i < key.reads as u32 },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            })
            .collect();
        let layout =
            self.device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: None, entries: &entries });
        let pl = self.device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: None,
            bind_group_layouts: &[Some(&layout)],
            immediate_size: MAX_IMMEDIATES,
        });
        let constants: Vec<(&str, f64)> = key.constants.iter().map(|(n, v)| (*n, *v as f64)).collect();
        let pipeline = self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(key.entry),
            layout: Some(&pl),
            module: &module,
            entry_point: Some(key.entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants: &constants,
                zero_initialize_workgroup_memory: false,
            },
            cache: None,
        });
        let k = Arc::new(Kernel { pipeline, layout, id: self.new_id() });
        self.kernels.lock().unwrap().insert(key, k.clone());
        k
    }

    /// Record one dispatch of `key` over `groups` workgroups with `bufs` bound in order.
    fn dispatch<P: bytemuck::Pod>(&self, key: KernelKey, bufs: &[&GpuTensor], params: &P, groups: [u32; 3]) {
        assert_eq!(bufs.len(), (key.reads + key.writes) as usize, "binding count of {}", key.entry);
        if groups.contains(&0) {
            return;
        }
        let max = self.limits.max_compute_workgroups_per_dimension;
        assert!(
            groups.iter().all(|&g| g <= max),
            "{}: grid {groups:?} exceeds {max} workgroups per dimension",
            key.entry
        );
        let k = self.kernel(key);
        let ids: Vec<u64> = bufs.iter().map(|t| t.storage.id).collect();
        let cache_key = (k.id, ids);
        let bind_group = {
            let mut cache = self.bind_groups.lock().unwrap();
            if cache.len() > 8192 {
                cache.clear(); // bounds memory held by bind groups of dropped temporaries
            }
            cache
                .entry(cache_key)
                .or_insert_with(|| {
                    let entries: Vec<wgpu::BindGroupEntry> = bufs
                        .iter()
                        .enumerate()
                        .map(|(i, t)| wgpu::BindGroupEntry {
                            binding: i as u32,
                            resource: t.storage.buffer.as_entire_binding(),
                        })
                        .collect();
                    self.device.create_bind_group(&wgpu::BindGroupDescriptor {
                        label: None,
                        layout: &k.layout,
                        entries: &entries,
                    })
                })
                .clone()
        };
        let mut imm = bytemuck::bytes_of(params).to_vec();
        assert!(imm.len() as u32 <= MAX_IMMEDIATES, "kernel parameters exceed {MAX_IMMEDIATES} bytes");
        imm.resize(imm.len().div_ceil(4) * 4, 0);
        self.pending.lock().unwrap().push(Cmd::Dispatch { pipeline: k.pipeline.clone(), bind_group, imm, groups });
        self.dispatches.fetch_add(1, Ordering::Relaxed);
    }

    /// A 1-D launch over `n` items with `wg`-wide workgroups, folded into 2-D when it exceeds the
    /// per-dimension limit (kernels compute `i = gid.x + gid.y · num_workgroups.x · wg`).
    fn grid_1d(&self, n: usize, wg: u32) -> [u32; 3] {
        let groups = n.div_ceil(wg as usize) as u32;
        let max = self.limits.max_compute_workgroups_per_dimension.min(65535);
        if groups <= max {
            [groups, 1, 1]
        } else {
            [max, groups.div_ceil(max), 1]
        }
    }

    fn submit_pending(&self, extra: Option<(&wgpu::Buffer, &wgpu::Buffer, u64, u64)>) {
        let cmds = std::mem::take(&mut *self.pending.lock().unwrap());
        if cmds.is_empty() && extra.is_none() {
            return;
        }
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        let mut i = 0;
        while i < cmds.len() {
            if let Cmd::Copy { src, src_off, dst, dst_off, bytes } = &cmds[i] {
                enc.copy_buffer_to_buffer(&src.buffer, *src_off, &dst.buffer, *dst_off, *bytes);
                i += 1;
                continue;
            }
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: None, timestamp_writes: None });
            while i < cmds.len() {
                match &cmds[i] {
                    Cmd::Dispatch { pipeline, bind_group, imm, groups } => {
                        pass.set_pipeline(pipeline);
                        pass.set_bind_group(0, bind_group, &[]);
                        pass.set_immediates(0, imm);
                        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
                        i += 1;
                    }
                    Cmd::Copy { .. } => break,
                }
            }
        }
        if let Some((src, dst, off, bytes)) = extra {
            enc.copy_buffer_to_buffer(src, off, dst, 0, bytes);
        }
        self.queue.submit(Some(enc.finish()));
        self.submits.fetch_add(1, Ordering::Relaxed);
    }

    /// Wait until the device is idle (benchmarks time whole submissions with this).
    pub fn sync(&self) {
        self.submit_pending(None);
        let _ = self.device.poll(wgpu::PollType::wait_indefinitely());
    }
}

impl Backend for GpuBackend {
    type Elem = f32;
    type Tensor = GpuTensor;

    fn describe(&self) -> String {
        format!("wgpu {} [gemm kernel: {:?}]", describe_adapter(&self.info), self.gemm_variant)
    }

    fn is_cpu(&self) -> bool {
        false
    }

    fn zeros(&self, shape: &[usize]) -> GpuTensor {
        let n: usize = shape.iter().product();
        // New buffers are zero-initialised by wgpu.
        View::new(self.alloc(n), shape)
    }

    fn from_host(&self, data: &[f32], shape: &[usize]) -> GpuTensor {
        assert_eq!(data.len(), shape.iter().product::<usize>(), "from_host: {} values for shape {shape:?}", data.len());
        let t = self.zeros(shape);
        self.write(&t, data);
        t
    }

    fn write(&self, t: &GpuTensor, data: &[f32]) {
        assert_eq!(data.len(), t.len(), "write: {} values into {:?}", data.len(), t.shape);
        if data.is_empty() {
            return;
        }
        // queue.write_buffer lands before the *next* submission, so earlier recorded work that
        // may read this buffer must be submitted first to keep program order.
        self.submit_pending(None);
        self.count_transfer(false, (data.len() * 4) as u64);
        self.queue.write_buffer(&t.storage.buffer, (t.offset * 4) as u64, bytemuck::cast_slice(data));
    }

    fn read(&self, t: &GpuTensor) -> Vec<f32> {
        let bytes = (t.len() * 4) as u64;
        if bytes == 0 {
            return Vec::new();
        }
        self.count_transfer(true, bytes);
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.submit_pending(Some((&t.storage.buffer, &staging, (t.offset * 4) as u64, bytes)));
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device.poll(wgpu::PollType::wait_indefinitely()).expect("device poll failed (device lost?)");
        rx.recv().expect("map callback").expect("mapping the readback buffer failed");
        let out = {
            let view = slice.get_mapped_range().expect("readback buffer is mapped");
            bytemuck::cast_slice::<u8, f32>(&view).to_vec()
        };
        staging.unmap();
        out
    }

    fn flush(&self) {
        self.submit_pending(None);
    }

    fn fill(&self, t: &GpuTensor, value: f32) {
        elementwise::fill(self, t, value);
    }

    fn copy(&self, src: &GpuTensor, dst: &GpuTensor) {
        assert_eq!(src.len(), dst.len(), "copy: {:?} -> {:?}", src.shape, dst.shape);
        no_alias("copy", dst, &[src]);
        if src.is_empty() {
            return;
        }
        self.pending.lock().unwrap().push(Cmd::Copy {
            src: src.storage.clone(),
            src_off: (src.offset * 4) as u64,
            dst: dst.storage.clone(),
            dst_off: (dst.offset * 4) as u64,
            bytes: (src.len() * 4) as u64,
        });
    }

    fn gemm(&self, a: &GpuTensor, b: &GpuTensor, bias: Option<&GpuTensor>, out: &GpuTensor, g: Gemm) {
        gemm::gemm(self, a, b, bias, out, g);
    }

    fn unary(&self, op: Unary, x: &GpuTensor, out: &GpuTensor) {
        elementwise::unary(self, op, x, out);
    }

    fn binary(&self, op: Binary, a: &GpuTensor, b: &GpuTensor, out: &GpuTensor) {
        elementwise::binary(self, op, a, b, out);
    }

    fn sum_rows(&self, x: &GpuTensor, mask: Option<&GpuTensor>, out: &GpuTensor, mean: bool, accumulate: bool) {
        reduce::sum_rows(self, x, mask, out, mean, accumulate);
    }

    fn copy_cols(&self, src: &GpuTensor, src_col: usize, dst: &GpuTensor, dst_col: usize, ncols: usize) {
        indexing::copy_cols(self, src, src_col, dst, dst_col, ncols);
    }

    fn copy_blocks(&self, src: Option<&GpuTensor>, dst: &GpuTensor, b: &Blocks) {
        indexing::copy_blocks(self, src, dst, b);
    }

    fn gather_rows(&self, src: &GpuTensor, idx: &[u32], out: &GpuTensor) {
        indexing::gather_rows(self, src, idx, out);
    }

    fn adam(&self, params: &GpuTensor, grads: &GpuTensor, m: &GpuTensor, v: &GpuTensor, step: AdamStep) {
        optim::adam(self, params, grads, m, v, step);
    }

    fn polyak(&self, target: &GpuTensor, source: &GpuTensor, rho: f32) {
        optim::polyak(self, target, source, rho);
    }

    fn sum_squares(&self, x: &GpuTensor, out: &GpuTensor) {
        reduce::sum_squares(self, x, out);
    }

    fn clip_by_norm(&self, g: &GpuTensor, sumsq: &GpuTensor, max_norm: f32) {
        optim::clip_by_norm(self, g, sumsq, max_norm);
    }

    fn randn(&self, out: &GpuTensor, key: u64, counter: u64) {
        random::randn(self, out, key, counter);
    }

    fn randn_streams(&self, out: &GpuTensor, keys: &GpuTensor, counter: u64) {
        random::randn_streams(self, out, keys, counter);
    }

    fn td_target(
        &self,
        sh: &LossShape,
        q_next: &GpuTensor,
        logp: Option<&GpuTensor>,
        log_alpha: &GpuTensor,
        rew: &GpuTensor,
        done: &GpuTensor,
        gamma: f64,
        y: &GpuTensor,
    ) {
        losses::td_target(self, sh, q_next, logp, log_alpha, rew, done, gamma, y);
    }

    fn squash(&self, sh: &LossShape, head: &GpuTensor, eps: &GpuTensor, a: &GpuTensor, logp: &GpuTensor) {
        losses::squash(self, sh, head, eps, a, logp);
    }

    fn smooth_action(&self, mu: &GpuTensor, eps: &GpuTensor, noise: f64, clip: f64, out: &GpuTensor) {
        losses::smooth_action(self, mu, eps, noise, clip, out);
    }

    fn critic_loss(
        &self,
        sh: &LossShape,
        q: &GpuTensor,
        y: &GpuTensor,
        w: &GpuTensor,
        dq: &GpuTensor,
        stats: &GpuTensor,
        update: u64,
    ) {
        losses::critic_loss(self, sh, q, y, w, dq, stats, update);
    }

    fn actor_loss(
        &self,
        sh: &LossShape,
        qa: &GpuTensor,
        logp: Option<&GpuTensor>,
        log_alpha: &GpuTensor,
        w: &GpuTensor,
        twin_min: bool,
        dqa: &GpuTensor,
        stats: &GpuTensor,
        update: u64,
    ) {
        losses::actor_loss(self, sh, qa, logp, log_alpha, w, twin_min, dqa, stats, update);
    }

    fn actor_grad(&self, sh: &LossShape, dxa: &GpuTensor, sac: Option<SacGrad<'_, GpuTensor>>, dout: &GpuTensor) {
        losses::actor_grad(self, sh, dxa, sac, dout);
    }

    fn alpha_step(
        &self,
        sh: &LossShape,
        logp: &GpuTensor,
        w_alpha: &GpuTensor,
        log_alpha: &GpuTensor,
        alpha_opt: &GpuTensor,
        stats: &GpuTensor,
        step: AlphaStep,
    ) {
        losses::alpha_step(self, sh, logp, w_alpha, log_alpha, alpha_opt, stats, step);
    }

    fn rnn_step(&self, shape: &RnnShape, t: usize, f: &RnnForward<GpuTensor>) {
        rnn::step(self, shape, t, f);
    }

    fn rnn_step_backward(&self, shape: &RnnShape, t: usize, g: &RnnBackward<GpuTensor>) {
        rnn::step_backward(self, shape, t, g);
    }
}
