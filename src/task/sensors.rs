//! The fixed depth camera: surface samples of the block and the peg, the
//! visible ones (facing the camera, no occluder on the ray to it) as the
//! noisy partial cloud, all of them as the privileged full cloud.

use super::physics::{
    Block, PegState, BLOCK_HALF, BLOCK_HEIGHT, HOLE_RADIUS, PEG_LENGTH, PEG_RADIUS,
};
use crate::rng::Rng;
use std::f64::consts::PI;

/// The camera's optical centre (m, world frame), above and in front of the
/// workspace.
pub const CAMERA: [f64; 3] = [0.52, -0.45, 0.45];
/// Points per message of each cloud.
pub const PARTIAL_POINTS: usize = 128;
pub const FULL_POINTS: usize = 128;
/// Of the full cloud's points, how many lie on the block (the rest on the peg).
const FULL_BLOCK_POINTS: usize = 96;
/// Per-point depth noise of the partial cloud (m, isotropic std).
pub const PC_SIGMA: f64 = 0.001;
const BLOCK_CANDIDATES: usize = 400;
const PEG_CANDIDATES: usize = 200;
/// The gripper's fingers and wrist, a box around the peg's top (half sizes,
/// m) with its centre this far above the peg's top.
pub(super) const GRIPPER_HALF: [f64; 3] = [0.035, 0.012, 0.03];
pub(super) const GRIPPER_LIFT: f64 = 0.01;

/// A surface sample in its object's frame (block: footprint centre on the
/// table; peg: the tip), with its outward normal.
#[derive(Clone, Copy, Debug)]
struct Sample {
    p: [f64; 3],
    n: [f64; 3],
}

/// The episode's surface samples, fixed at reset so the full cloud is the
/// same point set every step.
pub struct Surfaces {
    block: Vec<Sample>,
    peg: Vec<Sample>,
}

/// A box in the world: centre, yaw, half sizes.
struct Obb {
    c: [f64; 3],
    yaw: f64,
    half: [f64; 3],
}

impl Obb {
    /// Whether the segment o + t·d, t in (0, 1], passes through the box (or
    /// starts inside it).
    fn hits(&self, o: [f64; 3], d: [f64; 3]) -> bool {
        let (s, c) = self.yaw.sin_cos();
        let lo = [o[0] - self.c[0], o[1] - self.c[1], o[2] - self.c[2]];
        let o = [c * lo[0] + s * lo[1], -s * lo[0] + c * lo[1], lo[2]];
        let d = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
        let (mut t0, mut t1) = (1e-9, 1.0);
        for i in 0..3 {
            if d[i].abs() < 1e-15 {
                if o[i].abs() > self.half[i] {
                    return false;
                }
                continue;
            }
            let (a, b) = ((-self.half[i] - o[i]) / d[i], (self.half[i] - o[i]) / d[i]);
            t0 = f64::max(t0, a.min(b));
            t1 = f64::min(t1, a.max(b));
            if t0 > t1 {
                return false;
            }
        }
        true
    }
}

/// Whether the segment o + t·d, t in (0, 1], passes through the peg, a
/// vertical cylinder from `tip` up PEG_LENGTH (or starts inside it).
fn hits_peg(tip: [f64; 3], o: [f64; 3], d: [f64; 3]) -> bool {
    let (z0, z1) = (tip[2], tip[2] + PEG_LENGTH);
    let (ox, oy) = (o[0] - tip[0], o[1] - tip[1]);
    let r2 = PEG_RADIUS * PEG_RADIUS;
    let inside_z = |t: f64| {
        let z = o[2] + t * d[2];
        z >= z0 && z <= z1
    };
    // The side: |o_xy + t·d_xy|² = r².
    let a = d[0] * d[0] + d[1] * d[1];
    let b = 2.0 * (ox * d[0] + oy * d[1]);
    let c = ox * ox + oy * oy - r2;
    if a > 1e-18 {
        let disc = b * b - 4.0 * a * c;
        if disc >= 0.0 {
            let sq = disc.sqrt();
            let (ta, tb) = ((-b - sq) / (2.0 * a), (-b + sq) / (2.0 * a));
            if (ta > 1e-9 && ta <= 1.0 && inside_z(ta)) || (tb > 1e-9 && tb <= 1.0 && inside_z(tb))
            {
                return true;
            }
        }
    }
    // The caps.
    if d[2].abs() > 1e-15 {
        for z in [z0, z1] {
            let t = (z - o[2]) / d[2];
            if t > 1e-9 && t <= 1.0 {
                let (x, y) = (ox + t * d[0], oy + t * d[1]);
                if x * x + y * y <= r2 {
                    return true;
                }
            }
        }
    }
    false
}

fn gripper(peg: &PegState) -> Obb {
    Obb {
        c: [
            peg.tip[0],
            peg.tip[1],
            peg.tip[2] + PEG_LENGTH + GRIPPER_LIFT,
        ],
        yaw: peg.yaw,
        half: GRIPPER_HALF,
    }
}

fn block_box(block: &Block) -> Obb {
    Obb {
        c: [block.x, block.y, 0.5 * BLOCK_HEIGHT],
        yaw: block.yaw,
        half: [BLOCK_HALF, BLOCK_HALF, 0.5 * BLOCK_HEIGHT],
    }
}

fn rotate(yaw: f64, v: [f64; 3]) -> [f64; 3] {
    let (s, c) = yaw.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]
}

impl Surfaces {
    /// Area-uniform samples: the block's top face (less the hole) and four
    /// sides, the peg's side and bottom face. The block's underside rests on
    /// the table and the bore's wall is not sampled.
    pub fn sample(rng: &mut Rng) -> Surfaces {
        let h = BLOCK_HEIGHT;
        let a = BLOCK_HALF;
        let top_area = 4.0 * a * a - PI * HOLE_RADIUS * HOLE_RADIUS;
        let side_area = 2.0 * a * h;
        let block_area = top_area + 4.0 * side_area;
        let mut block = Vec::with_capacity(BLOCK_CANDIDATES);
        while block.len() < BLOCK_CANDIDATES {
            let u = rng.uniform() * block_area;
            if u < top_area {
                let (x, y) = (
                    a * (2.0 * rng.uniform() - 1.0),
                    a * (2.0 * rng.uniform() - 1.0),
                );
                if x.hypot(y) > HOLE_RADIUS {
                    block.push(Sample {
                        p: [x, y, h],
                        n: [0.0, 0.0, 1.0],
                    });
                }
            } else {
                let side = ((u - top_area) / side_area).floor().min(3.0);
                let along = a * (2.0 * rng.uniform() - 1.0);
                let z = h * rng.uniform();
                let yaw = side * 0.5 * PI;
                block.push(Sample {
                    p: rotate(yaw, [a, along, z]),
                    n: rotate(yaw, [1.0, 0.0, 0.0]),
                });
            }
        }
        let side_area = 2.0 * PI * PEG_RADIUS * PEG_LENGTH;
        let bottom_area = PI * PEG_RADIUS * PEG_RADIUS;
        let mut peg = Vec::with_capacity(PEG_CANDIDATES);
        for _ in 0..PEG_CANDIDATES {
            if rng.uniform() * (side_area + bottom_area) < side_area {
                let t = 2.0 * PI * rng.uniform();
                let z = PEG_LENGTH * rng.uniform();
                peg.push(Sample {
                    p: [PEG_RADIUS * t.cos(), PEG_RADIUS * t.sin(), z],
                    n: [t.cos(), t.sin(), 0.0],
                });
            } else {
                let r = PEG_RADIUS * rng.uniform().sqrt();
                let t = 2.0 * PI * rng.uniform();
                peg.push(Sample {
                    p: [r * t.cos(), r * t.sin(), 0.0],
                    n: [0.0, 0.0, -1.0],
                });
            }
        }
        Surfaces { block, peg }
    }

    fn block_world(block: &Block, s: &Sample) -> ([f64; 3], [f64; 3]) {
        let p = rotate(block.yaw, s.p);
        (
            [block.x + p[0], block.y + p[1], p[2]],
            rotate(block.yaw, s.n),
        )
    }

    fn peg_world(peg: &PegState, s: &Sample) -> ([f64; 3], [f64; 3]) {
        let p = rotate(peg.yaw, s.p);
        (
            [peg.tip[0] + p[0], peg.tip[1] + p[1], peg.tip[2] + p[2]],
            rotate(peg.yaw, s.n),
        )
    }

    /// The privileged cloud: the first FULL_BLOCK_POINTS block samples and
    /// the first peg samples, noise-free, x y z each (3 · FULL_POINTS).
    pub fn full_cloud(&self, block: &Block, peg: &PegState) -> Vec<f32> {
        let mut out = Vec::with_capacity(3 * FULL_POINTS);
        let block_pts = self.block[..FULL_BLOCK_POINTS]
            .iter()
            .map(|s| Self::block_world(block, s).0);
        let peg_pts = self.peg[..FULL_POINTS - FULL_BLOCK_POINTS]
            .iter()
            .map(|s| Self::peg_world(peg, s).0);
        for p in block_pts.chain(peg_pts) {
            out.extend(p.iter().map(|&v| v as f32));
        }
        out
    }

    /// The noise-free world points the camera sees: samples facing it with
    /// nothing between them and it (the peg and gripper hide the block, the
    /// gripper and block hide the peg; back-face culling handles each
    /// convex object's own far side).
    pub fn visible(&self, block: &Block, peg: &PegState) -> Vec<[f64; 3]> {
        let grip = gripper(peg);
        let bbox = block_box(block);
        let ray = |p: [f64; 3]| [CAMERA[0] - p[0], CAMERA[1] - p[1], CAMERA[2] - p[2]];
        let facing = |p: [f64; 3], n: [f64; 3]| {
            let d = ray(p);
            n[0] * d[0] + n[1] * d[1] + n[2] * d[2] > 0.0
        };
        let mut out = vec![];
        for s in &self.block {
            let (p, n) = Self::block_world(block, s);
            let d = ray(p);
            if facing(p, n) && !hits_peg(peg.tip, p, d) && !grip.hits(p, d) {
                out.push(p);
            }
        }
        for s in &self.peg {
            let (p, n) = Self::peg_world(peg, s);
            let d = ray(p);
            if facing(p, n) && !grip.hits(p, d) && !bbox.hits(p, d) {
                out.push(p);
            }
        }
        out
    }

    /// The partial cloud: PARTIAL_POINTS of the visible points drawn without
    /// replacement (with replacement when fewer are visible), each with
    /// Gaussian noise of PC_SIGMA. None when nothing is visible.
    pub fn partial_cloud(&self, block: &Block, peg: &PegState, rng: &mut Rng) -> Option<Vec<f32>> {
        let mut vis = self.visible(block, peg);
        if vis.is_empty() {
            return None;
        }
        let n = vis.len();
        let mut out = Vec::with_capacity(3 * PARTIAL_POINTS);
        for i in 0..PARTIAL_POINTS {
            let p = if n >= PARTIAL_POINTS {
                // A partial Fisher–Yates shuffle.
                let j = i + rng.below((n - i) as u64) as usize;
                vis.swap(i, j);
                vis[i]
            } else {
                vis[rng.below(n as u64) as usize]
            };
            out.extend(p.iter().map(|&v| (v + PC_SIGMA * rng.normal()) as f32));
        }
        Some(out)
    }
}
