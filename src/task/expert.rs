//! The scripted expert: perceive the hole from the partial cloud, approach
//! above it, descend to contact, spiral while pressing lightly until the
//! peg drops past the chamfer, then insert. It sees only what a policy
//! sees (the observation) plus the block's CAD model (its height, the hole
//! at its centre).

use super::physics::{
    BLOCK_HALF, BLOCK_HEIGHT, CHAMFER, INSERT_DEPTH, MAX_DELTA, MAX_DYAW, PEG_LENGTH, STIFFNESS,
};
use super::sim::Observation;

/// Observations averaged for the hole estimate, and the least top-face
/// points that make one.
const PERCEIVE_STEPS: usize = 5;
const MIN_TOP_POINTS: usize = 20;
/// Half-width of the height band taken as the top face (three times the
/// depth noise), and the margin below the tip that excludes peg points.
const TOP_BAND: f64 = 0.003;
const PEG_MARGIN: f64 = 0.005;
/// A top-face point needs another within this distance (m); isolated
/// points are clutter.
const NEIGHBOUR: f64 = 0.01;
/// Hover height of the tip above the block top before descending.
const HOVER: f64 = 0.01;
/// An approach this far below the hover height (m) is a descent already.
const BELOW_HOVER: f64 = 0.003;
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
/// A centre of pressure farther than this from the tip's axis (m) points
/// away from the hole; the peg then slides this far against it per step.
const COP_MIN: f64 = 0.002;
const GUIDE_STEP: f64 = 0.003;
/// The least upward force (N) for a meaningful centre of pressure.
const COP_FORCE: f64 = 1.0;
/// A contact this close to the hole estimate (m) starts the search.
const SEARCH_REACH: f64 = 0.015;
/// Low and this close (m) to the hole estimate, the tip is inside the
/// block's footprint (half-width 40 mm), where being low means being in the
/// bore, however far off a calibration error put the estimate.
const BORE_REACH: f64 = 0.03;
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
    /// Partial cloud points below the peg seen while perceiving.
    low: Vec<[f64; 3]>,
    perceived_steps: usize,
    total_perceive_steps: usize,
    /// Where the peg goes to clear the view, once chosen (only once).
    view: Option<[f64; 3]>,
    hole: Option<[f64; 2]>,
    /// The controller's setpoint as the expert's own commands moved it.
    setpoint: [f64; 3],
    yaw_setpoint: f64,
    spiral_angle: f64,
    search_centre: [f64; 2],
}

fn clamp3(d: [f64; 3], lim: f64) -> [f64; 3] {
    d.map(|v| v.clamp(-lim, lim))
}

/// The top face's points (x, y): the height band of width 2·TOP_BAND with
/// the most points (the horizontal face; the sides spread over the whole
/// height), found from the data so a calibration offset in z does not lose
/// it, less points with no neighbour within NEIGHBOUR.
fn top_face(low: &[[f64; 3]]) -> Vec<[f64; 2]> {
    let mut z: Vec<f64> = low.iter().map(|p| p[2]).collect();
    z.sort_by(f64::total_cmp);
    let (mut best, mut best_z, mut j) = (0, 0.0, 0);
    for i in 0..z.len() {
        while z[i] - z[j] > 2.0 * TOP_BAND {
            j += 1;
        }
        if i + 1 - j > best {
            best = i + 1 - j;
            best_z = 0.5 * (z[i] + z[j]);
        }
    }
    let band: Vec<[f64; 2]> = low
        .iter()
        .filter(|p| (p[2] - best_z).abs() <= TOP_BAND)
        .map(|p| [p[0], p[1]])
        .collect();
    let near = |a: &[f64; 2], b: &[f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]) < NEIGHBOUR;
    band.iter()
        .enumerate()
        .filter(|&(i, a)| band.iter().enumerate().any(|(j, b)| i != j && near(a, b)))
        .map(|(_, a)| *a)
        .collect()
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

/// The centre of pressure of the bottom face's contact relative to the tip,
/// from a wrench about the wrist: every bottom contact lies in the tip's
/// plane, PEG_LENGTH below the wrist, so τ = (r − L·ẑ) × F gives r. None
/// without a firm upward force.
fn pressure_centre(w: &[f32; 6]) -> Option<[f64; 2]> {
    let w = w.map(|v| v as f64);
    if w[2] < COP_FORCE {
        return None;
    }
    let l = PEG_LENGTH;
    Some([-(w[4] + l * w[0]) / w[2], (w[3] - l * w[1]) / w[2]])
}

impl Expert {
    /// Starts from the episode's first observation (the controller's
    /// setpoint starts at the peg's pose).
    pub fn new(first: &Observation) -> Expert {
        let p = first.proprio;
        Expert {
            phase: Phase::Perceive,
            top: vec![],
            low: vec![],
            perceived_steps: 0,
            total_perceive_steps: 0,
            view: None,
            hole: None,
            setpoint: [p[0] as f64, p[1] as f64, p[2] as f64],
            yaw_setpoint: 2.0 * (p[5] as f64).atan2(p[6] as f64),
            spiral_angle: 0.0,
            search_centre: [0.0; 2],
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The perceived hole centre (x, y), once estimated.
    pub fn hole_estimate(&self) -> Option<[f64; 2]> {
        self.hole
    }

    /// Takes the controller's actual setpoint, for labelling states that
    /// another controller's actions reached (the expert otherwise tracks
    /// the setpoint from its own commands).
    pub fn sync_setpoint(&mut self, setpoint: [f64; 3], yaw_setpoint: f64) {
        self.setpoint = setpoint;
        self.yaw_setpoint = yaw_setpoint;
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
        // Low over the block: in the bore. (Low elsewhere is beside the
        // block, a state only another controller's moves reach.)
        let near_hole = |reach: f64| {
            self.hole
                .is_some_and(|h| (h[0] - tip[0]).hypot(h[1] - tip[1]) < reach)
        };
        let in_bore = tip[2] < BLOCK_HEIGHT - 2.0 * CHAMFER && near_hole(BORE_REACH);
        let touched_near_hole = fz > CONTACT_FORCE && near_hole(SEARCH_REACH);
        let mut target = self.setpoint;
        match self.phase {
            Phase::Perceive => {
                // Only ticks with a cloud count towards the estimate.
                if let Some(pc) = &obs.pc_partial {
                    self.perceived_steps += 1;
                    for p in pc.chunks_exact(3) {
                        let p = [p[0] as f64, p[1] as f64, p[2] as f64];
                        // Below the peg: block, table clutter.
                        if p[2] < tip[2] - PEG_MARGIN {
                            self.low.push(p);
                        }
                    }
                }
                self.total_perceive_steps += 1;
                if self.perceived_steps >= PERCEIVE_STEPS {
                    self.top = top_face(&self.low);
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
                    self.low.clear();
                    self.perceived_steps = 0;
                    self.phase = Phase::Perceive;
                }
            }
            Phase::Approach if touched_near_hole => {
                // Only a state another controller reached: touching down
                // near the hole, search from here rather than lift off.
                self.phase = Phase::Search;
                self.search_centre = [tip[0], tip[1]];
                self.spiral_angle = 0.0;
            }
            Phase::Approach if tip[2] < BLOCK_HEIGHT + HOVER - BELOW_HOVER => {
                // Only a state another controller reached: already below the
                // hover height, descend from here rather than climb back.
                self.phase = Phase::Descend;
                let h = self.hole.expect("estimated before approaching");
                target = [h[0], h[1], self.setpoint[2] - DESCEND_STEP];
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
                    self.search_centre = self.hole.expect("estimated before descending");
                    self.spiral_angle = 0.0;
                } else {
                    // Over the estimate (where its own approach left the
                    // setpoint; another controller's may not have).
                    let h = self.hole.expect("estimated before descending");
                    target = [h[0], h[1], self.setpoint[2] - DESCEND_STEP];
                }
            }
            Phase::Search => {
                if in_bore {
                    self.phase = Phase::Insert;
                } else {
                    // Press with PRESS_FORCE: an admittance loop on the
                    // measured force moves the setpoint's height.
                    let dz = (0.5 * (fz - PRESS_FORCE) / STIFFNESS).clamp(-0.002, 0.002);
                    target[2] = self.setpoint[2] + dz;
                    match obs.wrench.and_then(|w| pressure_centre(&w)) {
                        // On the rim the bottom face touches on the side away
                        // from the hole: slide the other way, and search
                        // from there if the guidance fades.
                        Some(r) if r[0].hypot(r[1]) > COP_MIN => {
                            let n = r[0].hypot(r[1]);
                            target[0] = tip[0] - GUIDE_STEP * r[0] / n;
                            target[1] = tip[1] - GUIDE_STEP * r[1] / n;
                            self.search_centre = [tip[0], tip[1]];
                            self.spiral_angle = 0.0;
                        }
                        _ => {
                            let h = self.search_centre;
                            let r = PITCH * self.spiral_angle / (2.0 * std::f64::consts::PI);
                            self.spiral_angle += ARC_STEP / r.max(ARC_STEP);
                            if r > MAX_RADIUS {
                                self.spiral_angle = 0.0;
                            }
                            let (s, c) = self.spiral_angle.sin_cos();
                            target[0] = h[0] + r * c;
                            target[1] = h[1] + r * s;
                        }
                    }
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
