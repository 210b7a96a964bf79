//! The scripted expert: perceive the hole from the partial cloud, approach
//! above it, descend to contact, spiral while pressing lightly until the
//! peg drops past the chamfer, then insert. It sees only what a policy
//! sees (the observation) plus the block's CAD model (its height, the hole
//! at its centre).

use super::physics::{
    BLOCK_HALF, BLOCK_HEIGHT, CHAMFER, INSERT_DEPTH, MAX_DELTA, MAX_DYAW, STIFFNESS,
};
use super::sim::Observation;

/// Observations averaged for the hole estimate, and the least top-face
/// points that make one.
const PERCEIVE_STEPS: usize = 5;
const MIN_TOP_POINTS: usize = 20;
/// A partial cloud point within this of the block's top height is taken as
/// a top-face point (three times the depth noise).
const TOP_BAND: f64 = 0.003;
/// Hover height of the tip above the block top before descending.
const HOVER: f64 = 0.01;
const APPROACH_STEP: f64 = 0.008;
const DESCEND_STEP: f64 = 0.004;
/// Upward contact force that ends the descent (N).
const CONTACT_FORCE: f64 = 2.0;
/// Pressing force while searching and the most while inserting (N).
const PRESS_FORCE: f64 = 3.0;
const INSERT_FORCE: f64 = 8.0;
/// Spiral: radial pitch per turn, arc length per step, largest radius (m).
const PITCH: f64 = 0.0012;
const ARC_STEP: f64 = 0.0012;
const MAX_RADIUS: f64 = 0.008;
/// Steps the perception may take in all before the expert gives up.
const PERCEIVE_PATIENCE: usize = 40;
/// A fitted top face whose sides are off the block's by more than this is
/// partly hidden (by the gripper's shadow).
const SIDE_TOLERANCE: f64 = 0.006;
/// How far beside the block the peg moves to clear the camera's view.
const CLEAR_OFFSET: f64 = 0.13;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    Perceive,
    /// Moving the gripper out of the camera's view of the block.
    Clear,
    Approach,
    Descend,
    Search,
    Insert,
    Done,
}

pub struct Expert {
    phase: Phase,
    /// Top-face points (x, y) seen while perceiving.
    top: Vec<[f64; 2]>,
    perceived_steps: usize,
    total_perceive_steps: usize,
    /// Where the peg goes to clear the view, once chosen (only once).
    view: Option<[f64; 3]>,
    hole: Option<[f64; 2]>,
    /// The controller's setpoint as the expert's own commands moved it.
    setpoint: [f64; 3],
    yaw_setpoint: f64,
    spiral_angle: f64,
}

fn clamp3(d: [f64; 3], lim: f64) -> [f64; 3] {
    d.map(|v| v.clamp(-lim, lim))
}

/// The centre of the smallest bounding square-ish box of the top-face
/// points over yaws in 1° steps: the top face fills the block's square, so
/// the tightest box is aligned with it, and its centre (the hole) does not
/// move when the peg's shadow or points on the sides' top edges change the
/// point density inside it.
/// Also returns the box's side lengths.
fn square_fit(pts: &[[f64; 2]]) -> ([f64; 2], [f64; 2]) {
    let mut best = (f64::INFINITY, [0.0; 2], [0.0; 2]);
    for deg in 0..90 {
        let (s, c) = (deg as f64).to_radians().sin_cos();
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in pts {
            let uv = [c * p[0] + s * p[1], -s * p[0] + c * p[1]];
            for i in 0..2 {
                lo[i] = lo[i].min(uv[i]);
                hi[i] = hi[i].max(uv[i]);
            }
        }
        let area = (hi[0] - lo[0]) * (hi[1] - lo[1]);
        if area < best.0 {
            let (u, v) = (0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]));
            best = (
                area,
                [c * u - s * v, s * u + c * v],
                [hi[0] - lo[0], hi[1] - lo[1]],
            );
        }
    }
    (best.1, best.2)
}

impl Expert {
    /// Starts from the episode's first observation (the controller's
    /// setpoint starts at the peg's pose).
    pub fn new(first: &Observation) -> Expert {
        let p = first.proprio;
        Expert {
            phase: Phase::Perceive,
            top: vec![],
            perceived_steps: 0,
            total_perceive_steps: 0,
            view: None,
            hole: None,
            setpoint: [p[0] as f64, p[1] as f64, p[2] as f64],
            yaw_setpoint: 2.0 * (p[5] as f64).atan2(p[6] as f64),
            spiral_angle: 0.0,
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The perceived hole centre (x, y), once estimated.
    pub fn hole_estimate(&self) -> Option<[f64; 2]> {
        self.hole
    }

    /// The action (dx, dy, dz, dyaw) for this observation.
    pub fn act(&mut self, obs: &Observation) -> [f32; 4] {
        let tip = [
            obs.proprio[0] as f64,
            obs.proprio[1] as f64,
            obs.proprio[2] as f64,
        ];
        // Contact from the wrench, or without one from the tip lagging the
        // setpoint (the impedance spring's deflection).
        let fz = match obs.wrench {
            Some(w) => w[2] as f64,
            None => STIFFNESS * (tip[2] - self.setpoint[2]),
        };
        let in_bore = tip[2] < BLOCK_HEIGHT - 2.0 * CHAMFER;
        let mut target = self.setpoint;
        match self.phase {
            Phase::Perceive => {
                if let Some(pc) = &obs.pc_partial {
                    for p in pc.chunks_exact(3) {
                        if (p[2] as f64 - BLOCK_HEIGHT).abs() < TOP_BAND {
                            self.top.push([p[0] as f64, p[1] as f64]);
                        }
                    }
                }
                self.perceived_steps += 1;
                self.total_perceive_steps += 1;
                if self.perceived_steps >= PERCEIVE_STEPS {
                    let (centre, sides) = square_fit(&self.top);
                    let whole = self.top.len() >= MIN_TOP_POINTS
                        && sides
                            .iter()
                            .all(|s| (s - 2.0 * BLOCK_HALF).abs() < SIDE_TOLERANCE);
                    if whole {
                        self.hole = Some(centre);
                        self.phase = Phase::Approach;
                    } else if self.view.is_none() {
                        // Step sideways past the block, on the side the peg
                        // is already on, at the same height.
                        let x = if self.top.is_empty() {
                            tip[0]
                        } else {
                            self.top.iter().map(|p| p[0]).sum::<f64>() / self.top.len() as f64
                        };
                        let side = if tip[0] >= x { 1.0 } else { -1.0 };
                        self.view = Some([x + side * CLEAR_OFFSET, tip[1], tip[2]]);
                        self.phase = Phase::Clear;
                    } else if self.total_perceive_steps >= PERCEIVE_PATIENCE {
                        self.phase = Phase::Done;
                    }
                }
            }
            Phase::Clear => {
                let v = self.view.expect("chosen before clearing");
                target = v;
                let err = (0..3).map(|i| (v[i] - tip[i]).abs()).fold(0.0, f64::max);
                if err < 0.002 {
                    self.top.clear();
                    self.perceived_steps = 0;
                    self.phase = Phase::Perceive;
                }
            }
            Phase::Approach => {
                let h = self.hole.expect("estimated before approaching");
                target = [h[0], h[1], BLOCK_HEIGHT + HOVER];
                let err = (0..3)
                    .map(|i| (target[i] - tip[i]).abs())
                    .fold(0.0, f64::max);
                if err < 0.0015 {
                    self.phase = Phase::Descend;
                }
            }
            Phase::Descend => {
                if in_bore {
                    self.phase = Phase::Insert;
                } else if fz > CONTACT_FORCE {
                    self.phase = Phase::Search;
                    self.spiral_angle = 0.0;
                } else {
                    target[2] -= DESCEND_STEP;
                }
            }
            Phase::Search => {
                if in_bore {
                    self.phase = Phase::Insert;
                } else {
                    let h = self.hole.expect("estimated before searching");
                    let r = PITCH * self.spiral_angle / (2.0 * std::f64::consts::PI);
                    self.spiral_angle += ARC_STEP / r.max(ARC_STEP);
                    if r > MAX_RADIUS {
                        self.spiral_angle = 0.0;
                    }
                    let (s, c) = self.spiral_angle.sin_cos();
                    target = [h[0] + r * c, h[1] + r * s, tip[2] - PRESS_FORCE / STIFFNESS];
                }
            }
            Phase::Insert => {
                if tip[2] <= BLOCK_HEIGHT - INSERT_DEPTH - 0.001 {
                    self.phase = Phase::Done;
                } else if tip[2] > BLOCK_HEIGHT {
                    self.phase = Phase::Search;
                } else {
                    // Centre the setpoint on the peg so the controller does
                    // not press it against the bore wall, and press down.
                    target = [
                        tip[0],
                        tip[1],
                        (self.setpoint[2] - DESCEND_STEP).max(tip[2] - INSERT_FORCE / STIFFNESS),
                    ];
                }
            }
            Phase::Done => {}
        }
        let d = clamp3(
            [
                target[0] - self.setpoint[0],
                target[1] - self.setpoint[1],
                target[2] - self.setpoint[2],
            ],
            if self.phase == Phase::Approach {
                APPROACH_STEP
            } else {
                MAX_DELTA
            },
        );
        let dyaw = if self.phase == Phase::Done {
            0.0
        } else {
            (-self.yaw_setpoint).clamp(-MAX_DYAW, MAX_DYAW)
        };
        for (sp, di) in self.setpoint.iter_mut().zip(d) {
            *sp += di;
        }
        self.yaw_setpoint += dyaw;
        [d[0] as f32, d[1] as f32, d[2] as f32, dyaw as f32]
    }
}
