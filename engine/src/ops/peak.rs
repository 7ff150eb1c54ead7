//! FMA peak microbenchmark (shaders/fma_peak.comp): the device's own
//! arithmetic ceiling, against which the dense kernels are reported.

use super::{pipeline, registry};
use crate::error::{Error, Result};
use crate::vk::{Binding, Context, DType, Dispatch, Graph, Tensor};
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

/// Records one FMA-peak dispatch of `groups` workgroups, each invocation
/// running `iters` × 16 FMA chains and writing one f32 into `out` (which
/// must hold one per invocation). Also a long-running node for the tests of
/// the submission and timeout paths.
pub fn record(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    out: Binding,
    groups: u32,
    iters: u32,
) -> Result<()> {
    let p = pipeline::<PeakPush>(ctx, &registry::FMA_PEAK, &[])?;
    let need = u64::from(groups) * u64::from(p.workgroup_size()[0]) * 4;
    let have = out
        .size
        .unwrap_or_else(|| out.buffer.size().saturating_sub(out.offset));
    if have < need {
        return Err(Error::invalid(
            label,
            format!(
                "output `{}` has {have} bytes, {groups} workgroups write {need}",
                out.buffer.name()
            ),
        ));
    }
    let push = PeakPush {
        iters,
        a: 0.999,
        b: 0.001,
        _pad: 0,
    };
    g.dispatch(
        label,
        &p,
        &[("O", out.into())],
        &push,
        Dispatch::Fixed([groups, 1, 1]),
    )?;
    Ok(())
}

/// [`measure`] at the size every report compares with: 256 workgroups of
/// 2000 iterations.
pub fn measure_standard(ctx: &Arc<Context>) -> Result<Option<f64>> {
    measure(ctx, 256, 2000)
}

/// Measures sustained f32 FMA throughput in GFLOP/s (2 FLOP per FMA).
pub fn measure(ctx: &Arc<Context>, groups: u32, iters: u32) -> Result<Option<f64>> {
    let wg = pipeline::<PeakPush>(ctx, &registry::FMA_PEAK, &[])?.workgroup_size()[0];
    let out = Tensor::new(ctx, "peak.out", &[(groups * wg) as usize], DType::F32)?;
    let mut g = Graph::new("fma_peak");
    record(&mut g, ctx, "fma_peak", (&out).into(), groups, iters)?;
    let mut cg = g.compile(ctx)?;
    cg.run()?;
    cg.run()?;
    let Some(t) = cg.timings()? else {
        return Ok(None);
    };
    let flops = 2.0 * 16.0 * f64::from(iters) * f64::from(groups * wg);
    Ok(Some(flops / t[0].nanos))
}
