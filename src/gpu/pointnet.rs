//! The PointNet encoder (SPEC §5) on the GPU: the per-point layers but the
//! last through `matmul.wgsl` (ReLU epilogue), the last per-point layer
//! fused with the max-pool over points (`pointnet.wgsl`), the head MLP
//! through `matmul.wgsl`. Weights are uploaded once, as one flat buffer;
//! the buffers and bind groups of the last (clouds, points) shape are kept.

use super::kernels::POOL;
use super::params::PoolParams;
use super::{flags as fl, fold, Cols, Dispatch, Gpu};
use crate::cpu::pointnet::PointNetEncoder;
use crate::ensure;
use crate::error::Result;
use crate::model::Linear;
use std::sync::Arc;

struct Shape {
    clouds: usize,
    points: usize,
    input: wgpu::Buffer,
    output: wgpu::Buffer,
    readback: wgpu::Buffer,
    dispatches: Vec<Dispatch>,
}

pub struct GpuPointNet {
    gpu: Arc<Gpu>,
    weights: wgpu::Buffer,
    mlp: Vec<Linear>,
    head: Vec<Linear>,
    shape: Option<Shape>,
}

impl GpuPointNet {
    pub fn new(enc: &PointNetEncoder, gpu: Arc<Gpu>) -> Result<GpuPointNet> {
        let mut flat = Vec::new();
        let mut place = |l: &crate::cpu::pointnet::Dense| {
            let w = flat.len();
            flat.extend_from_slice(&l.weight);
            let b = flat.len();
            flat.extend_from_slice(&l.bias);
            Linear {
                w,
                b,
                out: l.out,
                inp: l.inp,
            }
        };
        let mlp: Vec<Linear> = enc.mlp.iter().map(&mut place).collect();
        let head: Vec<Linear> = enc.head.iter().map(&mut place).collect();
        gpu.check_size("the PointNet weights", (flat.len() * 4) as u64)?;
        Ok(GpuPointNet {
            weights: gpu.upload("pointnet weights", bytemuck::cast_slice(&flat)),
            gpu,
            mlp,
            head,
            shape: None,
        })
    }

    fn build(&self, clouds: usize, points: usize) -> Result<Shape> {
        let g = &self.gpu;
        let rows = clouds * points;
        let widest = self
            .mlp
            .iter()
            .chain(&self.head)
            .map(|l| l.out)
            .max()
            .unwrap_or(3);
        g.check_size(
            &format!("{clouds} clouds of {points} points"),
            (rows * widest * 4) as u64,
        )?;
        let input = g.scratch("points", rows * 3);
        let mut dispatches = Vec::new();
        let mut cur = input.clone();
        let (last, per_point) = self
            .mlp
            .split_last()
            .expect("the encoder has a per-point layer");
        for l in per_point {
            let y = g.scratch("pointwise", rows * l.out);
            dispatches.push(dense(
                g,
                &self.weights,
                *l,
                fl::BIAS | fl::RELU,
                rows,
                &cur,
                &y,
            ));
            cur = y;
        }
        let pooled = g.scratch("pooled", clouds * last.out);
        let p = g.params(&PoolParams::new(clouds, points, *last));
        dispatches.push(g.dispatch(
            POOL,
            &p,
            &[&self.weights, &cur, &pooled],
            fold((clouds * last.out).div_ceil(64)),
        ));
        cur = pooled;
        for (j, l) in self.head.iter().enumerate() {
            let relu = if j + 1 < self.head.len() { fl::RELU } else { 0 };
            let y = g.scratch("head", clouds * l.out);
            dispatches.push(dense(
                g,
                &self.weights,
                *l,
                fl::BIAS | relu,
                clouds,
                &cur,
                &y,
            ));
            cur = y;
        }
        let z = self.head.last().map_or(0, |l| l.out);
        Ok(Shape {
            clouds,
            points,
            input,
            readback: g.staging((clouds * z * 4) as u64),
            output: cur,
            dispatches,
        })
    }

    /// Latents `[clouds, z]` of `points [clouds, n_points, 3]`.
    pub fn encode(&mut self, points: &[f32], clouds: usize, n_points: usize) -> Result<Vec<f32>> {
        ensure!(
            clouds >= 1 && n_points >= 1,
            "pointnet: need at least one cloud of at least one point"
        );
        ensure!(
            points.len() == clouds * n_points * 3,
            "pointnet: {} values, expected clouds·points·3 = {}",
            points.len(),
            clouds * n_points * 3
        );
        if !self
            .shape
            .as_ref()
            .is_some_and(|s| s.clouds == clouds && s.points == n_points)
        {
            self.shape = Some(self.build(clouds, n_points)?);
        }
        let g = &self.gpu;
        let s = self.shape.as_ref().expect("the shape was just built");
        g.queue
            .write_buffer(&s.input, 0, bytemuck::cast_slice(points));
        let mut enc = g.encoder();
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            g.record(&mut pass, &s.dispatches, 0);
        }
        let z = self.head.last().map_or(0, |l| l.out);
        let bytes = g.finish_and_read(enc, &s.output, &s.readback, (clouds * z * 4) as u64)?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }
}

/// A matmul over whole rows of `x` into whole rows of `y`.
pub(super) fn dense(
    g: &Gpu,
    weights: &wgpu::Buffer,
    l: Linear,
    flags: u32,
    rows: usize,
    x: &wgpu::Buffer,
    y: &wgpu::Buffer,
) -> Dispatch {
    g.matmul(
        weights,
        l,
        flags,
        rows,
        (0, 1),
        (x, Cols::dense(l.inp)),
        (y, Cols::dense(l.out)),
    )
}
