//! The closed-loop simulator: random scene from a seed, observations with the
//! feature layout of the generated dataset (`docs/task.md`), optional sensor
//! corruptions for robustness evaluation.

use super::camera::{Camera, Frame, Look};
use super::physics::{Block, Physics, StepOut, BLOCK_HEIGHT};
use super::sensors::{Surfaces, PARTIAL_POINTS};
use crate::ensure;
use crate::error::Result;
use crate::rng::Rng;
use std::f64::consts::PI;

/// Control steps before an episode ends unfinished.
pub const MAX_STEPS: usize = 200;
/// Wrench sensor noise (std): force N, torque N·m.
pub const FORCE_SIGMA: f64 = 0.05;
pub const TORQUE_SIGMA: f64 = 0.002;
/// The gripper's opening (m) while it holds the peg, and its base grip force.
pub const GRIP_OPENING: f64 = 0.02;
const GRIP_FORCE: f64 = 20.0;
/// Fraction of the contact force the grasp controller adds to the grip.
const GRIP_GAIN: f64 = 0.5;

/// Sensor corruptions (all off by default).
#[derive(Clone, Debug, PartialEq)]
pub struct SimOptions {
    /// Std (m) of a random translation added to every partial cloud of an
    /// episode, drawn at reset (a camera calibration error).
    pub pc_noise: f64,
    /// Partial cloud points replaced each step by clutter, uniform in a box
    /// over the workspace.
    pub pc_distractors: usize,
    /// Per-step probability that the partial cloud drops out for a stretch
    /// of 3 to 8 steps.
    pub pc_occlusion: f64,
    /// The wrench is never delivered.
    pub no_wrench: bool,
    pub max_steps: usize,
    /// An RGB camera (`camera.rs`): each observation carries its frame.
    pub camera: Option<Camera>,
    /// Block and table colours shifted per episode by this amount in [0, 1]
    /// (`Look::shifted`), in the image only.
    pub rgb_color: f64,
    /// Coloured objects on the table per episode, in the image only.
    pub rgb_distractors: usize,
    /// Per-step probability that the image goes black for a stretch of 3 to
    /// 8 steps (the camera still delivers, its view blocked).
    pub rgb_occlusion: f64,
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            pc_noise: 0.0,
            pc_distractors: 0,
            pc_occlusion: 0.0,
            no_wrench: false,
            max_steps: MAX_STEPS,
            camera: None,
            rgb_color: 0.0,
            rgb_distractors: 0,
            rgb_occlusion: 0.0,
        }
    }
}

/// One control tick's sensing. Feature vectors are exactly what
/// `Dataset::load` yields for the generated files at the same tick.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    pub step: usize,
    /// `pc_partial`: PARTIAL_POINTS × (x, y, z), world frame, m. None when
    /// the camera delivered nothing this tick.
    pub pc_partial: Option<Vec<f32>>,
    /// `pc_full`: FULL_POINTS × (x, y, z), noise-free.
    pub pc_full: Vec<f32>,
    /// `wrench`: fx fy fz (N), tx ty tz (N·m) on the peg, about the wrist.
    pub wrench: Option<[f32; 6]>,
    /// `proprio`: tip x y z, quaternion x y z w (yaw only).
    pub proprio: [f32; 7],
    /// Gripper opening (m) and effort (N).
    pub gripper: [f32; 2],
    /// The impedance controller's commanded force and torque.
    pub commanded_wrench: [f32; 6],
    /// `rgb`: the camera's frame; None without a camera.
    pub rgb: Option<Frame>,
    /// `reward`: insertion progress in [0, 1].
    pub progress: f32,
    /// `hole`: the centre of the hole's mouth minus the tip, m, world axes:
    /// the ground truth the tip-relative clouds show, as a simulator records
    /// it for a supervised latent (docs/tokenizer.md).
    pub hole: [f32; 3],
}

#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub obs: Observation,
    pub reward: f32,
    pub done: bool,
    pub success: bool,
}

pub struct Simulator {
    opts: SimOptions,
    phys: Physics,
    surfaces: Surfaces,
    sensor_rng: Rng,
    option_rng: Rng,
    step: usize,
    pc_offset: [f64; 3],
    dropout_left: usize,
    done: bool,
    push: [f64; 3],
    /// The episode's appearance and the image corruptions' own stream.
    look: Look,
    rgb_rng: Rng,
    blank_left: usize,
}

/// Stream offsets, so sensor noise and corruptions never change the scene or
/// each other's draws.
const SENSOR_STREAM: u64 = 0x5EED_0001;
const OPTION_STREAM: u64 = 0x5EED_0002;
const RGB_STREAM: u64 = 0x5EED_0003;
/// The most image-only distractors an episode may have.
pub const MAX_RGB_DISTRACTORS: usize = 32;

impl Simulator {
    pub fn new(opts: SimOptions) -> Result<Simulator> {
        ensure!(
            opts.pc_noise.is_finite() && opts.pc_noise >= 0.0,
            "pc_noise must be a non-negative number of metres, got {}",
            opts.pc_noise
        );
        ensure!(
            opts.pc_distractors <= PARTIAL_POINTS,
            "pc_distractors must be at most {PARTIAL_POINTS}, got {}",
            opts.pc_distractors
        );
        ensure!(
            (0.0..=1.0).contains(&opts.pc_occlusion),
            "pc_occlusion must be a probability in [0, 1], got {}",
            opts.pc_occlusion
        );
        ensure!(opts.max_steps > 0, "max_steps must be positive");
        ensure!(
            (0.0..=1.0).contains(&opts.rgb_color),
            "rgb_color must be a shift amount in [0, 1], got {}",
            opts.rgb_color
        );
        ensure!(
            opts.rgb_distractors <= MAX_RGB_DISTRACTORS,
            "rgb_distractors must be at most {MAX_RGB_DISTRACTORS}, got {}",
            opts.rgb_distractors
        );
        ensure!(
            (0.0..=1.0).contains(&opts.rgb_occlusion),
            "rgb_occlusion must be a probability in [0, 1], got {}",
            opts.rgb_occlusion
        );
        let rgb_options =
            opts.rgb_color > 0.0 || opts.rgb_distractors > 0 || opts.rgb_occlusion > 0.0;
        ensure!(
            opts.camera.is_some() || !rgb_options,
            "the RGB corruptions need a camera"
        );
        let mut sim = Simulator {
            opts,
            phys: Physics::new(
                Block {
                    x: 0.0,
                    y: 0.0,
                    yaw: 0.0,
                },
                [0.0; 3],
                0.0,
            ),
            surfaces: Surfaces::sample(&mut Rng::new(0)),
            sensor_rng: Rng::new(0),
            option_rng: Rng::new(0),
            step: 0,
            pc_offset: [0.0; 3],
            dropout_left: 0,
            done: true,
            push: [0.0; 3],
            look: Look::default(),
            rgb_rng: Rng::new(0),
            blank_left: 0,
        };
        sim.reset(0);
        sim.done = true;
        Ok(sim)
    }

    /// A new random scene: block at x in [0.45, 0.60], y in [-0.12, 0.12],
    /// any yaw; the peg's tip at x in [0.35, 0.55], y in [-0.2, 0.2], z in
    /// [0.12, 0.18], gripper yaw in [-0.5, 0.5].
    pub fn reset(&mut self, seed: u64) -> Observation {
        let mut rng = Rng::new(seed);
        let mut u = |a: f64, b: f64| a + (b - a) * rng.uniform();
        let block = Block {
            x: u(0.45, 0.60),
            y: u(-0.12, 0.12),
            yaw: u(-PI, PI),
        };
        let tip = [u(0.35, 0.55), u(-0.2, 0.2), u(0.12, 0.18)];
        let yaw = u(-0.5, 0.5);
        self.phys = Physics::new(block, tip, yaw);
        self.surfaces = Surfaces::sample(&mut rng);
        self.sensor_rng = Rng::new(seed ^ SENSOR_STREAM);
        self.option_rng = Rng::new(seed ^ OPTION_STREAM);
        let s = self.opts.pc_noise;
        self.pc_offset = if s > 0.0 {
            [0, 1, 2].map(|_| s * self.option_rng.normal())
        } else {
            [0.0; 3]
        };
        // The image's corruptions draw from a stream of their own, so they
        // leave the scene, the sensor noise and the cloud's corruptions as
        // they were.
        self.rgb_rng = Rng::new(seed ^ RGB_STREAM);
        let mut look = Look::default();
        if self.opts.rgb_color > 0.0 {
            look = look
                .shifted(self.rgb_rng.next_u64(), self.opts.rgb_color)
                .expect("checked by new");
        }
        let n = self.opts.rgb_distractors;
        self.look = look.with_distractors(&block, n, self.rgb_rng.next_u64());
        self.blank_left = 0;
        self.step = 0;
        self.dropout_left = 0;
        self.done = false;
        self.push = [0.0; 3];
        let rest = StepOut {
            wrench: [0.0; 6],
            commanded: [0.0; 6],
            max_penetration: 0.0,
        };
        self.observe(&rest)
    }

    pub fn physics(&self) -> &Physics {
        &self.phys
    }

    /// An external force (N, world axes) on the peg's middle during the
    /// next step only.
    pub fn push_next(&mut self, force: [f64; 3]) -> Result<()> {
        ensure!(
            force.iter().all(|v| v.is_finite()),
            "push force {force:?} is not finite"
        );
        self.push = force;
        Ok(())
    }

    /// Clamps the action (dx, dy, dz in m, dyaw in rad) to the controller's
    /// limits and runs one control period.
    pub fn step(&mut self, action: [f32; 4]) -> Result<Step> {
        ensure!(!self.done, "the episode is over; call reset first");
        ensure!(
            action.iter().all(|v| v.is_finite()),
            "action {action:?} is not finite"
        );
        let out = self.phys.step(action.map(|v| v as f64), self.push);
        self.push = [0.0; 3];
        self.step += 1;
        let obs = self.observe(&out);
        let success = obs.progress >= 1.0;
        self.done = success || self.step >= self.opts.max_steps;
        Ok(Step {
            reward: obs.progress,
            obs,
            done: self.done,
            success,
        })
    }

    /// The camera's frame of the current state, black during an occlusion.
    fn frame(&mut self) -> Option<Frame> {
        let cam = self.opts.camera?;
        let p = self.opts.rgb_occlusion;
        if self.blank_left == 0 && p > 0.0 && self.rgb_rng.uniform() < p {
            self.blank_left = 3 + self.rgb_rng.below(6) as usize;
        }
        let rgb = if self.blank_left > 0 {
            self.blank_left -= 1;
            vec![0; cam.width() * cam.height() * 3]
        } else {
            cam.render(&self.phys, &self.look)
        };
        Some(Frame {
            width: cam.width(),
            height: cam.height(),
            rgb,
        })
    }

    fn observe(&mut self, out: &StepOut) -> Observation {
        let st = self.phys.state;
        let block = self.phys.block;
        // Sensor noise comes from its own stream and corruptions from
        // another, so turning an option on leaves the clean readings as
        // they were.
        let mut pc = self
            .surfaces
            .partial_cloud(&block, &st, &mut self.sensor_rng);
        let rng = &mut self.sensor_rng;
        let mut wrench = [0f32; 6];
        for (i, w) in wrench.iter_mut().enumerate() {
            let sigma = if i < 3 { FORCE_SIGMA } else { TORQUE_SIGMA };
            *w = (out.wrench[i] + sigma * rng.normal()) as f32;
        }
        if let Some(p) = pc.as_mut() {
            let k = self.opts.pc_distractors;
            for (i, v) in p.iter_mut().enumerate() {
                *v += self.pc_offset[i % 3] as f32;
            }
            for q in p[3 * (PARTIAL_POINTS - k)..].chunks_exact_mut(3) {
                let o = &mut self.option_rng;
                q[0] = (0.35 + 0.35 * o.uniform()) as f32;
                q[1] = (-0.25 + 0.5 * o.uniform()) as f32;
                q[2] = (0.2 * o.uniform()) as f32;
            }
        }
        if self.dropout_left == 0 && self.option_rng.uniform() < self.opts.pc_occlusion {
            self.dropout_left = 3 + self.option_rng.below(6) as usize;
        }
        if self.dropout_left > 0 {
            self.dropout_left -= 1;
            pc = None;
        }
        let f = &out.wrench;
        let contact = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
        let half = 0.5 * st.yaw;
        let proprio = [
            st.tip[0],
            st.tip[1],
            st.tip[2],
            0.0,
            0.0,
            half.sin(),
            half.cos(),
        ]
        .map(|v| v as f32);
        Observation {
            step: self.step,
            pc_partial: pc,
            pc_full: self.surfaces.full_cloud(&block, &st),
            wrench: (!self.opts.no_wrench).then_some(wrench),
            proprio,
            gripper: [
                GRIP_OPENING as f32,
                (GRIP_FORCE + GRIP_GAIN * contact) as f32,
            ],
            commanded_wrench: out.commanded.map(|v| v as f32),
            progress: self.phys.progress() as f32,
            rgb: self.frame(),
            hole: [
                block.x - st.tip[0],
                block.y - st.tip[1],
                BLOCK_HEIGHT - st.tip[2],
            ]
            .map(|v| v as f32),
        }
    }
}
