//! FMA peak microbenchmark (shaders/fma_peak.comp): the device's own
//! arithmetic ceiling, against which the dense kernels are reported.

use super::{pipeline, registry};
use crate::error::Result;
use crate::vk::{Access, Context, DType, Dispatch, Graph, Tensor};
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct PeakPush {
    pub iters: u32,
    pub a: f32,
    pub b: f32,
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<PeakPush>() == 16);

/// Measures sustained f32 FMA throughput in GFLOP/s (2 FLOP per FMA).
pub fn measure(ctx: &Arc<Context>, groups: u32, iters: u32) -> Result<Option<f64>> {
    let p = pipeline::<PeakPush>(ctx, &registry::FMA_PEAK, &[Access::Write], &[])?;
    let wg = p.workgroup_size()[0];
    let out = Tensor::new(ctx, "peak.out", &[(groups * wg) as usize], DType::F32)?;
    let mut g = Graph::new("fma_peak");
    let push = PeakPush {
        iters,
        a: 0.999,
        b: 0.001,
        _pad: 0,
    };
    g.dispatch(
        "fma_peak",
        &p,
        &[(&out).into()],
        &push,
        Dispatch::Fixed([groups, 1, 1]),
    )?;
    let mut cg = g.compile(ctx)?;
    cg.run()?;
    cg.run()?;
    let Some(t) = cg.timings()? else {
        return Ok(None);
    };
    let flops = 2.0 * 16.0 * f64::from(iters) * f64::from(groups * wg);
    Ok(Some(flops / t[0].nanos))
}
