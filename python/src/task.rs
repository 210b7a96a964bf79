//! `forcing.task.InsertionEnv`: the peg-in-hole simulator (docs/task.md)
//! with a gym-style `reset` / `step`.

use crate::convert::{f32_array, to_numpy, value_error, OrRaise};
use forcing::rng::Rng;
use forcing::task::camera::Camera;
use forcing::task::sim::{Observation, SimOptions, Simulator, MAX_STEPS};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// `InsertionEnv(seed=0, pc_noise=0.0, pc_distractors=0, pc_occlusion=0.0,
/// no_wrench=False, max_steps=200, rgb=None, rgb_color=0.0,
/// rgb_distractors=0, rgb_occlusion=0.0)`.
///
/// `reset()` starts the next scene: the i-th `reset()` of an env seeded `s`
/// is the scene of episode i of `forcing task eval --seed s` (`reset(seed=n)`
/// gives scene n itself). Observations are a dict by modality name, in raw
/// units: `pc_partial` `[128, 3]` (left out on a tick the camera gives
/// nothing), `wrench` `[6]` (left out with `no_wrench`), `proprio` `[7]`,
/// and with `rgb=(width, height)` the RGB camera's frame `rgb` as uint8
/// `[height, width, 3]` (`rgb_*` shift it as `task eval --rgb-*` does).
/// `step(action)` takes `[dx, dy, dz, dyaw]` and returns `(obs, reward,
/// done, info)`: the reward is insertion progress in [0, 1]; `info` holds
/// `success`, `step`, and the privileged and unmodelled sensors
/// (`pc_full`, `hole`, `gripper`, `commanded`).
#[pyclass(module = "forcing._forcing")]
pub struct InsertionEnv {
    sim: Simulator,
    seeds: Rng,
    scene: Option<u64>,
}

fn obs_dict<'py>(py: Python<'py>, o: &Observation) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    if let Some(p) = &o.pc_partial {
        d.set_item("pc_partial", to_numpy(py, &[p.len() / 3, 3], p.clone()))?;
    }
    if let Some(w) = &o.wrench {
        d.set_item("wrench", to_numpy(py, &[6], w.to_vec()))?;
    }
    d.set_item("proprio", to_numpy(py, &[7], o.proprio.to_vec()))?;
    if let Some(f) = &o.rgb {
        d.set_item("rgb", to_numpy(py, &[f.height, f.width, 3], f.rgb.clone()))?;
    }
    Ok(d)
}

fn info_dict<'py>(
    py: Python<'py>,
    o: &Observation,
    success: bool,
    scene: u64,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("success", success)?;
    d.set_item("step", o.step)?;
    d.set_item("scene", scene)?;
    d.set_item(
        "pc_full",
        to_numpy(py, &[o.pc_full.len() / 3, 3], o.pc_full.clone()),
    )?;
    d.set_item("hole", to_numpy(py, &[3], o.hole.to_vec()))?;
    d.set_item("gripper", to_numpy(py, &[2], o.gripper.to_vec()))?;
    d.set_item("commanded", to_numpy(py, &[6], o.commanded_wrench.to_vec()))?;
    Ok(d)
}

#[pymethods]
impl InsertionEnv {
    #[new]
    #[pyo3(signature = (seed=0, pc_noise=0.0, pc_distractors=0, pc_occlusion=0.0, no_wrench=false, max_steps=MAX_STEPS, rgb=None, rgb_color=0.0, rgb_distractors=0, rgb_occlusion=0.0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        seed: u64,
        pc_noise: f64,
        pc_distractors: usize,
        pc_occlusion: f64,
        no_wrench: bool,
        max_steps: usize,
        rgb: Option<(usize, usize)>,
        rgb_color: f64,
        rgb_distractors: usize,
        rgb_occlusion: f64,
    ) -> PyResult<InsertionEnv> {
        let camera = rgb.map(|(w, h)| Camera::new(w, h)).transpose().or_raise()?;
        let sim = Simulator::new(SimOptions {
            pc_noise,
            pc_distractors,
            pc_occlusion,
            no_wrench,
            max_steps,
            camera,
            rgb_color,
            rgb_distractors,
            rgb_occlusion,
        })
        .or_raise()?;
        Ok(InsertionEnv {
            sim,
            // The episode seeds of `task eval` and `task generate`:
            // successive draws of Rng::new(seed) (task::generate::episode_seeds).
            seeds: Rng::new(seed),
            scene: None,
        })
    }

    /// Starts a new scene (the next of the env's seed, or `seed`) and
    /// returns its first observation.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: Option<u64>) -> PyResult<Bound<'py, PyDict>> {
        let scene = seed.unwrap_or_else(|| self.seeds.next_u64());
        self.scene = Some(scene);
        let obs = self.sim.reset(scene);
        obs_dict(py, &obs)
    }

    /// One control period with `action` = `[dx, dy, dz, dyaw]` (m, rad;
    /// clamped to the controller's limits): `(obs, reward, done, info)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyDict>, f32, bool, Bound<'py, PyDict>)> {
        let Some(scene) = self.scene else {
            return Err(value_error("step called before reset"));
        };
        let a: Vec<f32> = if action.cast::<numpy::PyUntypedArray>().is_ok() {
            f32_array("action", action)?.1
        } else {
            action
                .extract()
                .map_err(|_| value_error("action takes 4 numbers: dx dy dz dyaw"))?
        };
        let a = forcing::evaluate::task_action(&a).or_raise()?;
        let step = self.sim.step(a).or_raise()?;
        Ok((
            obs_dict(py, &step.obs)?,
            step.reward,
            step.done,
            info_dict(py, &step.obs, step.success, scene)?,
        ))
    }

    /// The current scene's seed (None before the first reset).
    #[getter]
    fn scene(&self) -> Option<u64> {
        self.scene
    }
}
