//! Peg-in-hole contact physics: a vertical cylindrical peg, held at its top
//! by the gripper, driven by an impedance controller towards a setpoint that
//! the actions move; a block with a chamfered blind hole on a table.
//! Contacts are spring-dampers on penetration depth with velocity-level
//! Coulomb friction (stick and slip), integrated at 1 kHz under a 10 Hz
//! control loop (`docs/task.md`).
//!
//! World frame: z up, table top at z = 0. The tool point (the end-effector
//! pose) is the centre of the peg's bottom face, the "tip". The peg stays
//! vertical: the grasp is rigid and the controller holds roll and pitch, so
//! contact torques are measured but do not tilt it.

use std::f64::consts::FRAC_1_SQRT_2;

pub const BLOCK_HALF: f64 = 0.04;
pub const BLOCK_HEIGHT: f64 = 0.05;
pub const HOLE_RADIUS: f64 = 0.0105;
/// 45° chamfer width at the hole's mouth.
pub const CHAMFER: f64 = 0.001;
pub const HOLE_DEPTH: f64 = 0.035;
pub const PEG_RADIUS: f64 = 0.010;
pub const PEG_LENGTH: f64 = 0.08;
/// How far the peg's axis may be off the hole's beyond the clearance and
/// still enter the bore: the chamfer's contact compliance.
const BORE_SLACK: f64 = 0.0003;
/// Below the top by more than this (and not in the bore) the peg is beside
/// the block: more than the top face lets it sink under the largest forces.
const SIDE_DEPTH: f64 = 0.003;
/// Depth of the tip below the block top that counts as fully inserted.
pub const INSERT_DEPTH: f64 = 0.03;

pub const CONTROL_HZ: f64 = 10.0;
pub const SUBSTEPS: usize = 100;
const DT: f64 = 1.0 / (CONTROL_HZ * SUBSTEPS as f64);

/// Largest commanded translation per control step (m) and yaw (rad).
pub const MAX_DELTA: f64 = 0.01;
pub const MAX_DYAW: f64 = 0.1;
/// The setpoint is kept within this distance of the tip (anti-windup: the
/// commanded force stays below STIFFNESS · TRACK_LIMIT).
pub const TRACK_LIMIT: f64 = 0.03;

/// Effective Cartesian mass of arm and peg (kg).
const MASS: f64 = 0.5;
/// Translational impedance (N/m), critically damped.
pub const STIFFNESS: f64 = 1000.0;
const DAMPING: f64 = 44.72; // 2·sqrt(STIFFNESS · MASS)
const YAW_INERTIA: f64 = 0.002;
const YAW_STIFFNESS: f64 = 20.0;
const YAW_DAMPING: f64 = 0.4; // 2·sqrt(YAW_STIFFNESS · YAW_INERTIA)

/// Total contact stiffness (N/m) and damping (N·s/m) of one face, shared
/// among the bottom-face samples.
const CONTACT_K: f64 = 2.0e5;
const CONTACT_C: f64 = 50.0;
const MU: f64 = 0.3;

/// Samples of the peg's bottom face, offsets from the tip: centre, a ring at
/// r/2 and the rim, so partial overlaps with the hole and the chamfer give
/// the right force and centre of pressure.
fn bottom_samples() -> Vec<[f64; 2]> {
    let mut v = vec![[0.0, 0.0]];
    for (n, r) in [(6, 0.5 * PEG_RADIUS), (12, PEG_RADIUS)] {
        for i in 0..n {
            let a = 2.0 * std::f64::consts::PI * i as f64 / n as f64;
            v.push([r * a.cos(), r * a.sin()]);
        }
    }
    v
}

/// The block's pose on the table: centre of its footprint and yaw. The hole
/// is at the centre of its top face.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Block {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl Block {
    /// A world xy point in the block's frame.
    pub fn to_local(&self, x: f64, y: f64) -> (f64, f64) {
        let (s, c) = self.yaw.sin_cos();
        let (dx, dy) = (x - self.x, y - self.y);
        (c * dx + s * dy, -s * dx + c * dy)
    }

    pub fn to_world(&self, lx: f64, ly: f64) -> (f64, f64) {
        let (s, c) = self.yaw.sin_cos();
        (self.x + c * lx - s * ly, self.y + s * lx + c * ly)
    }
}

/// The peg's kinematic state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PegState {
    pub tip: [f64; 3],
    pub vel: [f64; 3],
    pub yaw: f64,
    pub yaw_rate: f64,
}

/// What one control step measured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOut {
    /// Force and torque on the peg from contacts and external pushes,
    /// world axes, torque about the wrist (the peg's top), averaged over the
    /// control period as a force sensor's anti-alias filter would.
    pub wrench: [f64; 6],
    /// The controller's commanded force and yaw torque at the period's end.
    pub commanded: [f64; 6],
    /// Largest penetration depth seen during the period (m).
    pub max_penetration: f64,
}

/// One contact at one substep: where, the unit normal (pushing the peg out),
/// the normal force magnitude and the depth.
struct Contact {
    point: [f64; 3],
    normal: [f64; 3],
    force: f64,
    depth: f64,
}

/// Where the peg's tip is relative to the block, which decides the surfaces
/// it can meet. Kept as state: a peg that entered the bore stays in it
/// (the wall holds it) until it rises out, and one that got below the top
/// beside the block meets the side walls, not the top.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Region {
    /// At or above the top face's level (less its compliance).
    Above,
    /// Below the chamfer, inside the hole.
    Bore,
    /// Below the top face's level, outside the block.
    Beside,
}

pub struct Physics {
    pub block: Block,
    pub state: PegState,
    region: Region,
    setpoint: [f64; 3],
    yaw_setpoint: f64,
    samples: Vec<[f64; 2]>,
}

/// Whether a peg whose axis is `d` off the hole's axis fits the bore.
fn fits_bore(d: f64) -> bool {
    d < HOLE_RADIUS - PEG_RADIUS + BORE_SLACK
}

pub(super) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(super) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

impl Physics {
    /// The peg at rest at `tip` with `yaw`; the setpoint starts there.
    pub fn new(block: Block, tip: [f64; 3], yaw: f64) -> Physics {
        Physics {
            block,
            state: PegState {
                tip,
                vel: [0.0; 3],
                yaw,
                yaw_rate: 0.0,
            },
            region: Region::Above,
            setpoint: tip,
            yaw_setpoint: yaw,
            samples: bottom_samples(),
        }
    }

    pub fn region(&self) -> Region {
        self.region
    }

    /// The region after a move of the tip (see `Region`).
    fn update_region(&mut self) {
        let z = self.state.tip[2];
        let top = BLOCK_HEIGHT;
        self.region = match self.region {
            Region::Above if z < top - CHAMFER && fits_bore(self.axis_offset()) => Region::Bore,
            Region::Above if z < top - SIDE_DEPTH => Region::Beside,
            Region::Bore if z >= top - CHAMFER => Region::Above,
            Region::Beside if z >= top - SIDE_DEPTH => Region::Above,
            r => r,
        };
    }

    /// The controller's setpoint (position, yaw).
    pub fn setpoint(&self) -> ([f64; 3], f64) {
        (self.setpoint, self.yaw_setpoint)
    }

    /// Distance of the peg's axis from the hole's axis.
    pub fn axis_offset(&self) -> f64 {
        let (lx, ly) = self.block.to_local(self.state.tip[0], self.state.tip[1]);
        lx.hypot(ly)
    }

    /// Insertion progress in [0, 1]: the tip's depth below the block top over
    /// INSERT_DEPTH, counted only with the peg inside the bore.
    pub fn progress(&self) -> f64 {
        if self.region != Region::Bore {
            return 0.0;
        }
        ((BLOCK_HEIGHT - self.state.tip[2]) / INSERT_DEPTH).clamp(0.0, 1.0)
    }

    /// The surface height under world point (x, y) for a point on the peg's
    /// bottom face, and its normal. `in_bore`: the tip is below the chamfer
    /// with the axis inside the hole, where only the hole's floor is below.
    fn surface(&self, x: f64, y: f64, in_bore: bool) -> (f64, [f64; 3]) {
        let up = [0.0, 0.0, 1.0];
        let top = BLOCK_HEIGHT;
        if in_bore {
            return (top - HOLE_DEPTH, up);
        }
        let (lx, ly) = self.block.to_local(x, y);
        if lx.abs() > BLOCK_HALF || ly.abs() > BLOCK_HALF {
            return (0.0, up);
        }
        let rho = lx.hypot(ly);
        if rho < HOLE_RADIUS {
            (top - HOLE_DEPTH, up)
        } else if rho < HOLE_RADIUS + CHAMFER {
            // The 45° chamfer: its normal points up and in, towards the axis.
            let (wx, wy) = self.block.to_world(lx / rho, ly / rho);
            let (ux, uy) = (wx - self.block.x, wy - self.block.y);
            let n = [-ux * FRAC_1_SQRT_2, -uy * FRAC_1_SQRT_2, FRAC_1_SQRT_2];
            (top - (HOLE_RADIUS + CHAMFER - rho), n)
        } else {
            (top, up)
        }
    }

    fn over_block(&self, x: f64, y: f64) -> bool {
        let (lx, ly) = self.block.to_local(x, y);
        lx.abs() <= BLOCK_HALF && ly.abs() <= BLOCK_HALF
    }

    /// The peg's side against the block's side walls, for a peg beside the
    /// block (axis at (lx, ly) in the block's frame): depth from the nearest
    /// point of the footprint square, or, for an axis inside it (pushed
    /// through), from the nearest edge, pushing the peg out.
    fn side_wall(&self, tip: [f64; 3], vel: [f64; 3], lx: f64, ly: f64) -> Option<Contact> {
        let a = BLOCK_HALF;
        let (cx, cy) = (lx.clamp(-a, a), ly.clamp(-a, a));
        let (dist, nl) = if (cx, cy) != (lx, ly) {
            let d = (lx - cx).hypot(ly - cy);
            (d, [(lx - cx) / d, (ly - cy) / d])
        } else if a - lx.abs() < a - ly.abs() {
            (-(a - lx.abs()), [lx.signum(), 0.0])
        } else {
            (-(a - ly.abs()), [0.0, ly.signum()])
        };
        let depth = PEG_RADIUS - dist;
        if depth <= 0.0 {
            return None;
        }
        let (s, c) = self.block.yaw.sin_cos();
        let n = [c * nl[0] - s * nl[1], s * nl[0] + c * nl[1], 0.0];
        let force = (CONTACT_K * depth - CONTACT_C * dot(vel, n)).max(0.0);
        let z_mid = 0.5 * (tip[2] + BLOCK_HEIGHT.min(tip[2] + PEG_LENGTH));
        Some(Contact {
            point: [
                tip[0] - n[0] * PEG_RADIUS,
                tip[1] - n[1] * PEG_RADIUS,
                z_mid,
            ],
            normal: n,
            force,
            depth,
        })
    }

    /// Every contact of the peg at `tip` moving at `vel`.
    fn contacts(&self, tip: [f64; 3], vel: [f64; 3]) -> Vec<Contact> {
        let mut out = vec![];
        let (lx, ly) = self.block.to_local(tip[0], tip[1]);
        let d = lx.hypot(ly);
        let top = BLOCK_HEIGHT;
        let in_bore = self.region == Region::Bore;
        let beside = self.region == Region::Beside;
        let k = CONTACT_K / self.samples.len() as f64;
        let c = CONTACT_C / self.samples.len() as f64;
        for s in &self.samples {
            let (x, y) = (tip[0] + s[0], tip[1] + s[1]);
            if beside && self.over_block(x, y) {
                continue;
            }
            let (h, n) = self.surface(x, y, in_bore);
            let gap = h - tip[2];
            if gap <= 0.0 {
                continue;
            }
            // Depth along the normal (the chamfer is at 45°).
            let depth = gap * n[2];
            let force = (k * depth - c * dot(vel, n)).max(0.0);
            out.push(Contact {
                point: [x, y, tip[2]],
                normal: n,
                force,
                depth,
            });
        }
        if beside {
            if let Some(ct) = self.side_wall(tip, vel, lx, ly) {
                out.push(ct);
            }
        }
        if in_bore {
            // The peg's side against the bore wall, along the inserted length.
            let depth = d + PEG_RADIUS - HOLE_RADIUS;
            if depth > 0.0 {
                let (wx, wy) = self.block.to_world(lx / d, ly / d);
                let u = [wx - self.block.x, wy - self.block.y, 0.0];
                let n = [-u[0], -u[1], 0.0];
                let force = (CONTACT_K * depth - CONTACT_C * dot(vel, n)).max(0.0);
                let z_mid = 0.5 * (tip[2] + (top - CHAMFER).min(tip[2] + PEG_LENGTH));
                out.push(Contact {
                    point: [
                        tip[0] + u[0] * PEG_RADIUS,
                        tip[1] + u[1] * PEG_RADIUS,
                        z_mid,
                    ],
                    normal: n,
                    force,
                    depth,
                });
            }
        }
        out
    }

    /// One control period: the action moves the setpoint (clamped to the
    /// step limits and kept within TRACK_LIMIT of the tip), then SUBSTEPS of
    /// impedance control and contact. `external` is a force on the peg's
    /// middle (a push), held for the period.
    pub fn step(&mut self, action: [f64; 4], external: [f64; 3]) -> StepOut {
        for (i, sp) in self.setpoint.iter_mut().enumerate() {
            let target = *sp + action[i].clamp(-MAX_DELTA, MAX_DELTA);
            let t = self.state.tip[i];
            *sp = target.clamp(t - TRACK_LIMIT, t + TRACK_LIMIT);
        }
        self.yaw_setpoint += action[3].clamp(-MAX_DYAW, MAX_DYAW);
        let mut sum = [0.0; 6];
        let mut commanded = [0.0; 6];
        let mut max_penetration: f64 = 0.0;
        for _ in 0..SUBSTEPS {
            let st = self.state;
            let f_cmd: [f64; 3] = std::array::from_fn(|i| {
                STIFFNESS * (self.setpoint[i] - st.tip[i]) - DAMPING * st.vel[i]
            });
            let tau_cmd = YAW_STIFFNESS * (self.yaw_setpoint - st.yaw) - YAW_DAMPING * st.yaw_rate;
            commanded = [f_cmd[0], f_cmd[1], f_cmd[2], 0.0, 0.0, tau_cmd];
            let contacts = self.contacts(st.tip, st.vel);
            let wrist = [st.tip[0], st.tip[1], st.tip[2] + PEG_LENGTH];
            let mid = [st.tip[0], st.tip[1], st.tip[2] + 0.5 * PEG_LENGTH];
            let mut measured = [0.0; 6];
            let add = |m: &mut [f64; 6], p: [f64; 3], f: [f64; 3]| {
                let r = [p[0] - wrist[0], p[1] - wrist[1], p[2] - wrist[2]];
                let t = cross(r, f);
                for i in 0..3 {
                    m[i] += f[i];
                    m[3 + i] += t[i];
                }
            };
            // Velocity after the smooth forces, then friction as an impulse
            // per contact that at most stops the sliding: exact sticking
            // below μ·N, sliding friction μ·N above.
            let mut v = st.vel;
            let mut f_total = [
                f_cmd[0] + external[0],
                f_cmd[1] + external[1],
                f_cmd[2] + external[2],
            ];
            add(&mut measured, mid, external);
            for ct in &contacts {
                max_penetration = max_penetration.max(ct.depth);
                let f = [
                    ct.force * ct.normal[0],
                    ct.force * ct.normal[1],
                    ct.force * ct.normal[2],
                ];
                add(&mut measured, ct.point, f);
                for i in 0..3 {
                    f_total[i] += f[i];
                }
            }
            for i in 0..3 {
                v[i] += DT / MASS * f_total[i];
            }
            for ct in &contacts {
                let vn = dot(v, ct.normal);
                let vt = [
                    v[0] - vn * ct.normal[0],
                    v[1] - vn * ct.normal[1],
                    v[2] - vn * ct.normal[2],
                ];
                let speed = dot(vt, vt).sqrt();
                if speed == 0.0 {
                    continue;
                }
                let impulse = (MU * ct.force * DT).min(MASS * speed);
                let f = [
                    -impulse / DT * vt[0] / speed,
                    -impulse / DT * vt[1] / speed,
                    -impulse / DT * vt[2] / speed,
                ];
                add(&mut measured, ct.point, f);
                for i in 0..3 {
                    v[i] += DT / MASS * f[i];
                }
            }
            let s = &mut self.state;
            s.vel = v;
            for (p, vi) in s.tip.iter_mut().zip(v) {
                *p += DT * vi;
            }
            s.yaw_rate += DT / YAW_INERTIA * tau_cmd;
            s.yaw += DT * s.yaw_rate;
            self.update_region();
            for i in 0..6 {
                sum[i] += measured[i];
            }
        }
        StepOut {
            wrench: sum.map(|v| v / SUBSTEPS as f64),
            commanded,
            max_penetration,
        }
    }
}
