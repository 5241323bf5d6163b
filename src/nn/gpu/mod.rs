//! The nn layer's kernels on a GPU, through wgpu compute shaders (`--features gpu`; issue 26,
//! its first part): a device, f32 tensors in device memory, and the operations one dense
//! layer's training step needs — GEMM with either operand transposed (batched over ensemble
//! members, bias in its epilogue), activation forward and backward, the bias gradient's column
//! sum and the Adam update — recorded into **one command buffer per submission**
//! ([`Recorder`]), so a whole step goes to the device with no host round trip.
//!
//! Why wgpu: one code base runs on Vulkan (NVIDIA, AMD, Intel), Metal and DX12, builds without a
//! CUDA toolkit, and its kernels run on Mesa's lavapipe (a Vulkan device on the CPU), so every
//! kernel is tested on machines without a GPU (`scripts/setup.sh` unpacks lavapipe;
//! docs/perf/lavapipe.md).
//!
//! Determinism: every kernel sums in a fixed order that does not depend on the launch shape
//! (each GEMM output is one `fma` chain over the depth, in order; the column sum adds rows in
//! order), so one device and driver give the same bytes for the same inputs. Results are not
//! the CPU's bits — the device rounds differently (contraction into fma) — and the tests hold
//! each kernel to the CPU within the float error bound of its operation.

use std::sync::mpsc;
use wgpu::util::DeviceExt;

mod mlp;
mod rl;
pub use mlp::{Acts, GpuMlp, GpuNet, Moments, fuse_cols, split_cols};
pub use rl::{Cols, LossTerm, NO_SLOT};

/// Environment variable that picks an adapter by a case-insensitive part of its name
/// (`llvmpipe` for lavapipe); unset: the fastest kind present (discrete > integrated > virtual >
/// CPU).
pub const ADAPTER_ENV: &str = "CARI_GPU_ADAPTER";

/// What can go wrong on the device.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No usable adapter (no Vulkan/Metal/DX12 device, or none matching [`ADAPTER_ENV`]).
    #[error("no GPU adapter{0}")]
    NoAdapter(String),
    /// The adapter refused a device.
    #[error("GPU adapter {adapter}: device request failed: {msg}")]
    Device {
        /// The adapter's name.
        adapter: String,
        /// wgpu's message.
        msg: String,
    },
    /// A tensor too small for the operation asked of it, or a launch past the device's limits.
    #[error("GPU {op}: {msg}")]
    Shape {
        /// The operation.
        op: &'static str,
        /// What did not fit.
        msg: String,
    },
    /// Reading a tensor back failed (the device was lost, or a kernel faulted).
    #[error("GPU readback failed: {0}")]
    Readback(String),
}

/// Which device a result came from: part of a stage's identity once stages run on a GPU, so
/// caches from two devices (or drivers) never mix.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct DeviceInfo {
    /// Adapter name (`NVIDIA H100 80GB HBM3`, `llvmpipe (LLVM 15.0.6, 256 bits)`).
    pub name: String,
    /// Graphics API (`Vulkan`, `Metal`, `Dx12`).
    pub backend: String,
    /// `DiscreteGpu`, `Cpu`, ….
    pub device_type: String,
    /// Driver name and version string.
    pub driver: String,
}

/// Elements per workgroup of the elementwise kernels (their `@workgroup_size`).
const WG: u32 = 256;
/// Output tile of one GEMM workgroup (gemm.wgsl's `TM` and `TN`).
const TILE: u32 = 64;

/// One device with the kernels compiled for it.
pub struct Gpu {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: DeviceInfo,
    max_groups: u32,
    /// The most bytes one tensor may hold: the smaller of the device's buffer and storage
    /// binding limits (past them wgpu would fail validation, which panics).
    max_bytes: u64,
    gemm: wgpu::ComputePipeline,
    act_forward: wgpu::ComputePipeline,
    act_backward: wgpu::ComputePipeline,
    col_sum: wgpu::ComputePipeline,
    adam: wgpu::ComputePipeline,
    mse_grad: wgpu::ComputePipeline,
    rl: rl::Kernels,
    /// Bound as the GEMM's bias when it has none (every binding needs a buffer).
    no_bias: wgpu::Buffer,
}

/// f32 values in device memory.
pub struct Tensor {
    buf: wgpu::Buffer,
    len: usize,
}

impl Tensor {
    /// Number of f32 values.
    pub fn len(&self) -> usize {
        self.len
    }
    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// One GEMM `C = beta·C + op(A)·op(B) (+ bias)` over `batch` products, with the shapes and
/// layout of [`crate::nn::gemm::gemm`]: `op(A)` is `[m, k]` (stored `[k, m]` when `at`), `op(B)` is
/// `[k, n]` (stored `[n, k]` when `bt`), product `i` at element offsets `i·m·k`, `i·k·n`, `i·m·n`
/// (and its bias at `i·n`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gemm {
    /// Rows of `op(A)` and `C`.
    pub m: usize,
    /// Depth.
    pub k: usize,
    /// Columns of `op(B)` and `C`.
    pub n: usize,
    /// A is stored transposed.
    pub at: bool,
    /// B is stored transposed.
    pub bt: bool,
    /// Weight of the old `C` (0: `C` is overwritten and may hold anything, NaN included).
    pub beta: f32,
    /// Independent products (ensemble members).
    pub batch: usize,
}

impl Gemm {
    /// One product `[m, k]·[k, n]` into a fresh `C`.
    pub fn new(m: usize, k: usize, n: usize) -> Self {
        Gemm { m, k, n, at: false, bt: false, beta: 0.0, batch: 1 }
    }
}

/// Adam's step constants for one update, as [`crate::nn::Adam::step`] folds them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamStep {
    /// `lr·√(1−β₂ᵗ)/(1−β₁ᵗ)`.
    pub step: f32,
    /// `ε·√(1−β₂ᵗ)`.
    pub eps: f32,
}

impl AdamStep {
    /// The constants of update number `t` (from 1) at learning rate `lr`.
    pub fn at(lr: f32, t: i32) -> Self {
        let (step, eps) = crate::nn::adam::step_constants(lr, t);
        AdamStep { step, eps }
    }
}

fn pipeline(device: &wgpu::Device, module: &wgpu::ShaderModule, entry: &str) -> wgpu::ComputePipeline {
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(entry),
        layout: None,
        module,
        entry_point: Some(entry),
        compilation_options: Default::default(),
        cache: None,
    })
}

fn block_on<F: std::future::Future>(f: F) -> F::Output {
    pollster::block_on(f)
}

/// Rank of an adapter kind when none is named: lower is preferred.
fn kind_rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

/// The adapters wgpu sees (Vulkan, Metal, DX12), with their [`DeviceInfo`], preferred first.
pub fn adapters() -> Vec<DeviceInfo> {
    sorted_adapters().iter().map(|a| info_of(&a.get_info())).collect()
}

/// The adapters of the compute-capable backends, preferred first ([`kind_rank`]).
fn sorted_adapters() -> Vec<wgpu::Adapter> {
    let backends = wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12;
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = backends;
    let mut list = block_on(wgpu::Instance::new(desc).enumerate_adapters(backends));
    list.sort_by_key(|a| kind_rank(a.get_info().device_type));
    list
}

/// The adapter `want` names (a case-insensitive part of its name), else the most capable one.
fn pick(want: Option<&str>) -> Result<wgpu::Adapter, GpuError> {
    let list = sorted_adapters();
    let seen: Vec<String> = list.iter().map(|a| a.get_info().name).collect();
    match want {
        Some(w) => {
            let w = w.to_lowercase();
            list.into_iter().find(|a| a.get_info().name.to_lowercase().contains(&w)).ok_or_else(|| {
                GpuError::NoAdapter(format!(
                    " named like `{w}` ({ADAPTER_ENV}); adapters seen: {}",
                    if seen.is_empty() { "none".into() } else { seen.join(", ") }
                ))
            })
        }
        None => list.into_iter().next().ok_or_else(|| {
            GpuError::NoAdapter(
                ": wgpu found no Vulkan, Metal or DX12 device (on Linux without a GPU, `scripts/setup.sh` \
                 unpacks Mesa's lavapipe under third_party/lavapipe and `make test` points the Vulkan \
                 loader at it; see docs/perf/lavapipe.md)"
                    .into(),
            )
        }),
    }
}

/// The adapter name part [`ADAPTER_ENV`] asks for, if set.
fn wanted() -> Option<String> {
    std::env::var(ADAPTER_ENV).ok().filter(|s| !s.is_empty())
}

fn info_of(i: &wgpu::AdapterInfo) -> DeviceInfo {
    DeviceInfo {
        name: i.name.clone(),
        backend: format!("{:?}", i.backend),
        device_type: format!("{:?}", i.device_type),
        driver: format!("{} {}", i.driver, i.driver_info).trim().to_string(),
    }
}

impl Gpu {
    /// Opens the adapter [`ADAPTER_ENV`] names, else the most capable one, and compiles the
    /// kernels for it.
    pub fn open() -> Result<Gpu, GpuError> {
        Self::open_named(wanted().as_deref())
    }

    /// The adapter [`Gpu::open`] would open, without opening it (no device, no kernels
    /// compiled): what a plan needs to know, and to fail on when there is none.
    pub fn chosen() -> Result<DeviceInfo, GpuError> {
        pick(wanted().as_deref()).map(|a| info_of(&a.get_info()))
    }

    /// [`Gpu::open`] with the adapter name part given (`None`: the most capable one).
    pub fn open_named(want: Option<&str>) -> Result<Gpu, GpuError> {
        let adapter = pick(want)?;
        let info = info_of(&adapter.get_info());
        let limits = adapter.limits();
        let (device, queue) = block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("cari"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| GpuError::Device { adapter: info.name.clone(), msg: e.to_string() })?;
        let gemm_src = wgpu::ShaderSource::Wgsl(include_str!("gemm.wgsl").into());
        let gemm_mod =
            device.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some("gemm"), source: gemm_src });
        let ew_src = wgpu::ShaderSource::Wgsl(include_str!("elementwise.wgsl").into());
        let ew =
            device.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some("elementwise"), source: ew_src });
        let no_bias = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("no bias"),
            size: 4,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        Ok(Gpu {
            gemm: pipeline(&device, &gemm_mod, "main"),
            act_forward: pipeline(&device, &ew, "act_forward"),
            act_backward: pipeline(&device, &ew, "act_backward"),
            col_sum: pipeline(&device, &ew, "col_sum"),
            adam: pipeline(&device, &ew, "adam"),
            mse_grad: pipeline(&device, &ew, "mse_grad"),
            rl: rl::Kernels::new(&device),
            max_groups: limits.max_compute_workgroups_per_dimension,
            max_bytes: limits.max_buffer_size.min(limits.max_storage_buffer_binding_size),
            no_bias,
            device,
            queue,
            info,
        })
    }

    /// The device the kernels run on.
    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }

    /// Bytes for `len` values, or why the device cannot hold them.
    fn bytes_for(&self, op: &'static str, len: usize) -> Result<u64, GpuError> {
        let bytes = (len.max(1) as u64).saturating_mul(4);
        if bytes > self.max_bytes {
            return Err(GpuError::Shape {
                op,
                msg: format!("{len} values ({bytes} bytes) exceed the device's {} bytes per tensor", self.max_bytes),
            });
        }
        Ok(bytes)
    }

    /// A tensor holding `data`.
    pub fn upload(&self, data: &[f32]) -> Result<Tensor, GpuError> {
        self.bytes_for("upload", data.len())?;
        let bytes = if data.is_empty() { vec![0; 4] } else { words(&[], data) };
        let buf = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: None,
            contents: &bytes,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        });
        Ok(Tensor { buf, len: data.len() })
    }

    /// A tensor of `len` zeros.
    pub fn zeros(&self, len: usize) -> Result<Tensor, GpuError> {
        let size = self.bytes_for("zeros", len)?;
        let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Ok(Tensor { buf, len })
    }

    /// Overwrites a tensor with `data` (same length), in queue order with submissions.
    pub fn write(&self, t: &Tensor, data: &[f32]) -> Result<(), GpuError> {
        same_len(t, data)?;
        if !data.is_empty() {
            self.queue.write_buffer(&t.buf, 0, &words(&[], data));
        }
        Ok(())
    }

    /// Reads a tensor back (waits for every submission before it).
    pub fn download(&self, t: &Tensor) -> Result<Vec<f32>, GpuError> {
        if t.len == 0 {
            return Ok(Vec::new());
        }
        let size = (t.len * 4) as u64;
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&t.buf, 0, &staging, 0, size);
        self.queue.submit([enc.finish()]);
        let slice = staging.slice(..);
        let (tx, rx) = mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| GpuError::Readback(e.to_string()))?;
        rx.recv().map_err(|e| GpuError::Readback(e.to_string()))?.map_err(|e| GpuError::Readback(e.to_string()))?;
        let view = slice.get_mapped_range().map_err(|e| GpuError::Readback(e.to_string()))?;
        let out = view.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        drop(view);
        staging.unmap();
        Ok(out)
    }

    /// Reads a tensor back and zeroes it (a loss sum kept on the device, read at a log point).
    pub fn take(&self, t: &Tensor) -> Result<Vec<f32>, GpuError> {
        let v = self.download(t)?;
        self.write(t, &vec![0.0; t.len])?;
        Ok(v)
    }

    /// Starts recording operations for one submission.
    pub fn record(&self) -> Recorder<'_> {
        Recorder { gpu: self, ops: Vec::new() }
    }

    /// Waits until the device has finished everything submitted.
    pub fn wait(&self) -> Result<(), GpuError> {
        self.device.poll(wgpu::PollType::wait_indefinitely()).map(|_| ()).map_err(|e| GpuError::Readback(e.to_string()))
    }
}

/// Operations recorded for one submission ([`Recorder::submit`]); each runs after the ones
/// recorded before it and sees what they wrote.
///
/// Recording builds each operation's bind group (its tensors and launch parameters); encoding
/// waits for `submit`, which puts every run of dispatches into one compute pass. An operation
/// list can be kept as a [`Plan`] and replayed into later recorders, so a training step on the
/// same tensors costs its encoding only: the host's share, which bounds small networks on a
/// real GPU (`cari bench-nn gpu-host`).
pub struct Recorder<'g> {
    gpu: &'g Gpu,
    ops: Vec<Op>,
}

/// One recorded operation.
#[derive(Clone)]
enum Op {
    Dispatch {
        pipe: wgpu::ComputePipeline,
        bind: wgpu::BindGroup,
        groups: (u32, u32, u32),
    },
    /// `len` bytes from `src` to `dst` at this point of the command stream.
    Copy {
        src: wgpu::Buffer,
        dst: wgpu::Buffer,
        len: u64,
    },
}

/// Operations recorded once ([`Recorder::plan_since`]) to replay into later submissions
/// ([`Recorder::replay`]): the same kernels on the same tensors with the same launch
/// parameters, so the same bytes as recording them again.
#[derive(Clone, Default)]
pub struct Plan {
    ops: Vec<Op>,
}

impl Plan {
    /// Operations (dispatches and writes) it holds: what a step costs in launches.
    pub fn len(&self) -> usize {
        self.ops.len()
    }
    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.ops.is_empty()
    }
}

fn words(u: &[u32], f: &[f32]) -> Vec<u8> {
    let mut b: Vec<u8> = u.iter().flat_map(|v| v.to_le_bytes()).collect();
    b.extend(f.iter().flat_map(|v| v.to_le_bytes()));
    b
}

fn u32_of(op: &'static str, what: &str, v: usize) -> Result<u32, GpuError> {
    u32::try_from(v).map_err(|_| GpuError::Shape { op, msg: format!("{what} = {v} is past 2^32") })
}

/// `write`s take exactly a tensor's length (a shorter one would leave stale values behind).
fn same_len(t: &Tensor, data: &[f32]) -> Result<(), GpuError> {
    if data.len() != t.len {
        return Err(GpuError::Shape { op: "write", msg: format!("{} values into a tensor of {}", data.len(), t.len) });
    }
    Ok(())
}

fn need(op: &'static str, name: &str, t: &Tensor, len: usize) -> Result<(), GpuError> {
    if t.len < len {
        return Err(GpuError::Shape { op, msg: format!("{name} holds {} values, the operation reads {len}", t.len) });
    }
    Ok(())
}

impl Recorder<'_> {
    /// Operations recorded so far.
    pub fn len(&self) -> usize {
        self.ops.len()
    }
    /// Whether none is recorded.
    pub fn is_empty(&self) -> bool {
        self.ops.is_empty()
    }

    /// The operations recorded after the first `from` (a [`Recorder::len`] taken earlier),
    /// kept to [`Recorder::replay`] later.
    pub fn plan_since(&self, from: usize) -> Plan {
        Plan { ops: self.ops[from.min(self.ops.len())..].to_vec() }
    }

    /// Appends a plan's operations, as if recorded again here.
    pub fn replay(&mut self, plan: &Plan) {
        self.ops.extend(plan.ops.iter().cloned());
    }

    /// Replays `plan`, or, the first time (`None`), records it with `record` and keeps it: a
    /// step's operations are recorded once and replayed by every later step of its shape.
    pub fn replay_or_record(
        &mut self,
        plan: &mut Option<Plan>,
        record: impl FnOnce(&mut Self) -> Result<(), GpuError>,
    ) -> Result<(), GpuError> {
        match plan {
            Some(p) => self.replay(p),
            None => {
                let from = self.len();
                record(self)?;
                *plan = Some(self.plan_since(from));
            }
        }
        Ok(())
    }

    /// Overwrites `t` with `data` at this point of the submission: operations recorded before
    /// read the old values, those after the new ones (unlike [`Gpu::write`], which lands before
    /// the whole submission). For per-step constants of a replayed [`Plan`].
    pub fn write(&mut self, t: &Tensor, data: &[f32]) -> Result<(), GpuError> {
        same_len(t, data)?;
        if data.is_empty() {
            return Ok(());
        }
        let src = self.gpu.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: None,
            contents: &words(&[], data),
            usage: wgpu::BufferUsages::COPY_SRC,
        });
        self.ops.push(Op::Copy { src, dst: t.buf.clone(), len: (data.len() * 4) as u64 });
        Ok(())
    }

    fn dispatch(
        &mut self,
        pipe: &wgpu::ComputePipeline,
        params: &[u8],
        bufs: &[&wgpu::Buffer],
        groups: (u32, u32, u32),
    ) {
        let dev = &self.gpu.device;
        let uniform = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: None,
            contents: params,
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let mut entries = vec![wgpu::BindGroupEntry { binding: 0, resource: uniform.as_entire_binding() }];
        for (k, b) in bufs.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry { binding: k as u32 + 1, resource: b.as_entire_binding() });
        }
        let bind = dev.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &pipe.get_bind_group_layout(0),
            entries: &entries,
        });
        self.ops.push(Op::Dispatch { pipe: pipe.clone(), bind, groups });
    }

    /// Workgroups for `len` elements: a 2-D grid when one dimension would pass the limit.
    fn groups_1d(&self, op: &'static str, len: usize) -> Result<(u32, u32, u32), GpuError> {
        let g = u32_of(op, "workgroups", len.div_ceil(WG as usize).max(1))?;
        let x = g.min(self.gpu.max_groups);
        let y = g.div_ceil(x);
        if y > self.gpu.max_groups {
            return Err(GpuError::Shape {
                op,
                msg: format!("{len} elements need more workgroups than the device has"),
            });
        }
        Ok((x, y, 1))
    }

    /// `C = beta·C + op(A)·op(B)`, plus `bias[j]` on every row when given (a layer's affine map).
    pub fn gemm(&mut self, g: Gemm, a: &Tensor, b: &Tensor, c: &Tensor, bias: Option<&Tensor>) -> Result<(), GpuError> {
        const OP: &str = "gemm";
        let (m, k, n, batch) = (g.m, g.k, g.n, g.batch);
        need(OP, "A", a, batch * m * k)?;
        need(OP, "B", b, batch * k * n)?;
        need(OP, "C", c, batch * m * n)?;
        if let Some(bias) = bias {
            need(OP, "bias", bias, batch * n)?;
        }
        if m == 0 || n == 0 || batch == 0 {
            return Ok(());
        }
        let gx = u32_of(OP, "column tiles", n.div_ceil(TILE as usize))?;
        let gy = u32_of(OP, "row tiles", m.div_ceil(TILE as usize))?;
        let gz = u32_of(OP, "batch", batch)?;
        if gx.max(gy).max(gz) > self.gpu.max_groups {
            return Err(GpuError::Shape {
                op: OP,
                msg: format!("{m}×{n}×{batch} needs more workgroups than the device has"),
            });
        }
        let flags = u32::from(g.at) | (u32::from(g.bt) << 1) | (u32::from(bias.is_some()) << 2);
        let u = [
            u32_of(OP, "m", m)?,
            u32_of(OP, "k", k)?,
            u32_of(OP, "n", n)?,
            flags,
            g.beta.to_bits(),
            u32_of(OP, "m·k", m * k)?,
            u32_of(OP, "k·n", k * n)?,
            u32_of(OP, "m·n", m * n)?,
        ];
        let bias_buf = bias.map_or(&self.gpu.no_bias, |t| &t.buf);
        let gpu = self.gpu;
        self.dispatch(&gpu.gemm, &words(&u, &[]), &[&a.buf, &b.buf, &c.buf, bias_buf], (gx, gy, gz));
        Ok(())
    }

    /// In place `z ← act(z)` over `len` values, writing `act′(z)` into `deriv`
    /// ([`crate::nn::dense::activate_train`]; linear writes neither).
    pub fn act_forward(
        &mut self,
        act: crate::nn::Activation,
        z: &Tensor,
        deriv: &Tensor,
        len: usize,
    ) -> Result<(), GpuError> {
        const OP: &str = "act_forward";
        need(OP, "z", z, len)?;
        need(OP, "deriv", deriv, len)?;
        let mode = match act {
            crate::nn::Activation::Linear => return Ok(()),
            crate::nn::Activation::Swish => 1,
            crate::nn::Activation::Relu => 2,
            crate::nn::Activation::Tanh => 3,
        };
        let groups = self.groups_1d(OP, len)?;
        let gpu = self.gpu;
        self.dispatch(
            &gpu.act_forward,
            &ew_params(u32_of(OP, "len", len)?, mode, 0, false, [0.0; 2]),
            &[&z.buf, &deriv.buf],
            groups,
        );
        Ok(())
    }

    /// In place `dh ← dh·act′(z)` over `len` values (the first step of a layer's backward pass).
    pub fn act_backward(&mut self, dh: &Tensor, deriv: &Tensor, len: usize) -> Result<(), GpuError> {
        const OP: &str = "act_backward";
        need(OP, "dh", dh, len)?;
        need(OP, "deriv", deriv, len)?;
        let groups = self.groups_1d(OP, len)?;
        let gpu = self.gpu;
        self.dispatch(
            &gpu.act_backward,
            &ew_params(u32_of(OP, "len", len)?, 0, 0, false, [0.0; 2]),
            &[&dh.buf, &deriv.buf],
            groups,
        );
        Ok(())
    }

    /// `out[j] = Σ_r x[r·cols + j]` over `rows` rows in order (a bias gradient); with
    /// `accumulate`, `out[j] +=` instead.
    pub fn col_sum(
        &mut self,
        x: &Tensor,
        rows: usize,
        cols: usize,
        out: &Tensor,
        accumulate: bool,
    ) -> Result<(), GpuError> {
        self.col_sums(x, 1, rows, cols, out, accumulate)
    }

    /// [`Recorder::col_sum`] of each of `groups` stacked `[rows, cols]` blocks of `x` into its
    /// own `cols` values of `out` (`[groups, cols]`): the bias gradients of stacked members.
    pub fn col_sums(
        &mut self,
        x: &Tensor,
        groups: usize,
        rows: usize,
        cols: usize,
        out: &Tensor,
        accumulate: bool,
    ) -> Result<(), GpuError> {
        const OP: &str = "col_sum";
        need(OP, "x", x, groups * rows * cols)?;
        need(OP, "out", out, groups * cols)?;
        let wgs = self.groups_1d(OP, groups * cols)?;
        let gpu = self.gpu;
        let params = ew_params(
            u32_of(OP, "groups", groups)?,
            u32_of(OP, "rows", rows)?,
            u32_of(OP, "cols", cols)?,
            accumulate,
            [0.0; 2],
        );
        self.dispatch(&gpu.col_sum, &params, &[&x.buf, &out.buf], wgs);
        Ok(())
    }

    /// One Adam update of `len` parameters ([`crate::nn::Adam::step`] for one buffer).
    pub fn adam(
        &mut self,
        s: AdamStep,
        param: &Tensor,
        grad: &Tensor,
        m: &Tensor,
        v: &Tensor,
        len: usize,
    ) -> Result<(), GpuError> {
        let consts = self.gpu.upload(&[s.step, s.eps])?;
        self.adam_with(&consts, param, grad, m, v, len)
    }

    /// [`Recorder::adam`] with its step constants read from `consts` (`[step, eps]` of an
    /// [`AdamStep`]) when it runs: a [`Plan`]'s updates, whose constants
    /// [`Recorder::write`] sets before each replay.
    pub fn adam_with(
        &mut self,
        consts: &Tensor,
        param: &Tensor,
        grad: &Tensor,
        m: &Tensor,
        v: &Tensor,
        len: usize,
    ) -> Result<(), GpuError> {
        const OP: &str = "adam";
        for (name, t) in [("param", param), ("grad", grad), ("m", m), ("v", v)] {
            need(OP, name, t, len)?;
        }
        need(OP, "consts", consts, 2)?;
        let groups = self.groups_1d(OP, len)?;
        let gpu = self.gpu;
        let params = ew_params(u32_of(OP, "len", len)?, 0, 0, false, [0.0; 2]);
        self.dispatch(&gpu.adam, &params, &[&param.buf, &grad.buf, &m.buf, &v.buf, &consts.buf], groups);
        Ok(())
    }

    /// `grad = 2·(pred − target)/len` over `len` values: the output gradient of the mean
    /// squared error ([`crate::nn::mlp::Mlp::mse_step`]'s, with `scale` = 1/len).
    pub fn mse_grad(&mut self, pred: &Tensor, target: &Tensor, grad: &Tensor, len: usize) -> Result<(), GpuError> {
        const OP: &str = "mse_grad";
        for (name, t) in [("pred", pred), ("target", target), ("grad", grad)] {
            need(OP, name, t, len)?;
        }
        let groups = self.groups_1d(OP, len)?;
        let gpu = self.gpu;
        let params = ew_params(u32_of(OP, "len", len)?, 0, 0, false, [1.0 / len.max(1) as f32, 0.0]);
        self.dispatch(&gpu.mse_grad, &params, &[&pred.buf, &target.buf, &grad.buf], groups);
        Ok(())
    }

    /// `acc[0] += mean((pred − target)²)` over `len` values and `acc[1] += 1`: a training
    /// loss summed on the device over many steps, read back when the host needs it (the
    /// average is `acc[0] / acc[1]`). Sums in f32, in a fixed order.
    /// ([`Recorder::loss_sum`] of the squared error into slot 0, counted in slot 1.)
    pub fn mse_loss(&mut self, pred: &Tensor, target: &Tensor, acc: &Tensor, len: usize) -> Result<(), GpuError> {
        let scale = 1.0 / len.max(1) as f32;
        self.loss_sum(LossTerm::SquaredError, pred, Some(target), acc, len, 0, 1, scale)
    }

    /// Sends everything recorded to the device as one command buffer (each run of dispatches
    /// in one compute pass; WebGPU orders a pass's dispatches and makes each one's writes
    /// visible to the next); returns at once.
    pub fn submit(self) {
        let mut enc = self.gpu.device.create_command_encoder(&Default::default());
        let mut ops = self.ops.iter().peekable();
        while ops.peek().is_some() {
            if let Some(Op::Copy { src, dst, len }) = ops.peek() {
                enc.copy_buffer_to_buffer(src, 0, dst, 0, *len);
                ops.next();
                continue;
            }
            let mut pass = enc.begin_compute_pass(&Default::default());
            while let Some(Op::Dispatch { pipe, bind, groups }) = ops.peek() {
                pass.set_pipeline(pipe);
                pass.set_bind_group(0, bind, &[]);
                pass.dispatch_workgroups(groups.0, groups.1, groups.2);
                ops.next();
            }
        }
        self.gpu.queue.submit([enc.finish()]);
    }
}

/// elementwise.wgsl's `Params`: `len`, `mode`, `cols`, `accumulate`, then `step` and `eps` (the
/// MSE kernels' scale in `step`) and Adam's β's as the CPU rounds them.
fn ew_params(len: u32, mode: u32, cols: u32, accumulate: bool, [step, eps]: [f32; 2]) -> Vec<u8> {
    use crate::nn::adam::{B1, B2};
    words(&[len, mode, cols, u32::from(accumulate)], &[step, eps, B1, 1.0 - B1, B2, 1.0 - B2, 0.0, 0.0])
}
