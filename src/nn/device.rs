//! Which device a stage or a run trains on, and opening it: the one rule for every caller
//! (pipeline stages, `cari train`, behaviour runs). A GPU is named by its adapter (`<name> via
//! <backend>, <driver>`), which goes into a stage's key or a run's config, so results from two
//! devices never stand in for each other.

use crate::error::{Error, Result};

/// The GPU adapter a train stage on `device` runs on, as its key names it (`<name> via
/// <backend>, <driver>`; `None` on the CPU). Choosing it is the check: no adapter, or a binary
/// without the backend, fails here, before any stage runs. Only the adapter is looked up
/// (`Gpu::chosen`): the device is opened, and its kernels compiled, by the stage that trains.
pub fn gpu_identity(device: crate::nn::Device) -> Result<Option<String>> {
    match device {
        crate::nn::Device::Cpu => Ok(None),
        crate::nn::Device::Gpu => chosen_gpu().map(Some),
    }
}

/// An opened GPU; a binary without the backend can never hold one.
#[cfg(feature = "gpu")]
pub type OpenGpu = crate::nn::gpu::Gpu;
#[cfg(not(feature = "gpu"))]
pub type OpenGpu = std::convert::Infallible;

#[cfg(feature = "gpu")]
fn gpu_err(e: crate::nn::gpu::GpuError) -> Error {
    Error::Invalid(format!("device = \"gpu\": {e}"))
}

#[cfg(feature = "gpu")]
fn identity(i: &crate::nn::gpu::DeviceInfo) -> String {
    format!("{} via {}, {}", i.name, i.backend, i.driver)
}

#[cfg(feature = "gpu")]
fn chosen_gpu() -> Result<String> {
    crate::nn::gpu::Gpu::chosen().map(|i| identity(&i)).map_err(gpu_err)
}

#[cfg(feature = "gpu")]
fn open_gpu() -> Result<(OpenGpu, String)> {
    let g = crate::nn::gpu::Gpu::open().map_err(gpu_err)?;
    let id = identity(g.info());
    Ok((g, id))
}

#[cfg(not(feature = "gpu"))]
fn no_backend() -> Error {
    Error::Invalid(
        "device = \"gpu\": this binary was built without the GPU backend (`--features gpu`; `make build` has it)"
            .into(),
    )
}

#[cfg(not(feature = "gpu"))]
fn chosen_gpu() -> Result<String> {
    Err(no_backend())
}

#[cfg(not(feature = "gpu"))]
fn open_gpu() -> Result<(OpenGpu, String)> {
    Err(no_backend())
}

/// Opens the GPU a stage was planned on (its key names the adapter), refusing another;
/// `what` names the stage in the log.
pub fn open_planned_gpu(planned: &str, what: &str) -> Result<OpenGpu> {
    let (gpu, id) = open_gpu()?;
    if id != planned {
        return Err(Error::Invalid(format!(
            "device = \"gpu\": {what} was planned on {planned}, but this process opened {id} \
             (set CARI_GPU_ADAPTER to the planned one, or plan it again here)"
        )));
    }
    tracing::info!("{what}: on {id}");
    Ok(gpu)
}
