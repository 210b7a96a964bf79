//! The noise-level matrix and its blocks (SPEC §4, MDF §IV-B). Every entry
//! (t, m) of a window is a `condition` (given, fed at a fixed level), a
//! `target` (denoised from level K to 0) or a `discard` (noise at level K).
//! The named modes are presets over a window of `history + future` steps.

use crate::config::{Config, Fusion, Role};
use crate::error::Result;
use crate::{bail, ensure};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Block {
    Condition = 0,
    Target = 1,
    Discard = 2,
}

impl Block {
    pub fn from_code(code: i32) -> Option<Block> {
        match code {
            0 => Some(Block::Condition),
            1 => Some(Block::Target),
            2 => Some(Block::Discard),
            _ => None,
        }
    }
}

/// Blocks and condition levels of a batch of windows, `[B, T, M]` row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Blocks {
    pub batch: usize,
    pub steps: usize,
    pub modalities: usize,
    pub block: Vec<Block>,
    /// The fixed level of each condition entry (ignored elsewhere).
    pub cond_level: Vec<u32>,
}

impl Blocks {
    /// All entries of one kind, condition levels 0.
    pub fn filled(batch: usize, steps: usize, modalities: usize, kind: Block) -> Blocks {
        let n = batch * steps * modalities;
        Blocks {
            batch,
            steps,
            modalities,
            block: vec![kind; n],
            cond_level: vec![0; n],
        }
    }

    /// From the i32 codes of a tensor file, with optional condition levels.
    pub fn from_codes(
        shape: [usize; 3],
        codes: &[i32],
        levels: Option<&[i32]>,
        k: usize,
    ) -> Result<Blocks> {
        let [batch, steps, modalities] = shape;
        let n = batch * steps * modalities;
        ensure!(
            codes.len() == n,
            "block has {} values, expected {n}",
            codes.len()
        );
        let mut block = Vec::with_capacity(n);
        for (i, &c) in codes.iter().enumerate() {
            match Block::from_code(c) {
                Some(b) => block.push(b),
                None => bail!("block: entry {i} has code {c}; codes are 0 (condition), 1 (target), 2 (discard)"),
            }
        }
        let cond_level = match levels {
            None => vec![0; n],
            Some(l) => {
                ensure!(l.len() == n, "levels has {} values, expected {n}", l.len());
                let mut out = Vec::with_capacity(n);
                for (i, &v) in l.iter().enumerate() {
                    ensure!(
                        v >= 0 && v as usize <= k,
                        "levels: entry {i} is {v}, outside 0..={k}"
                    );
                    out.push(v as u32);
                }
                out
            }
        };
        Ok(Blocks {
            batch,
            steps,
            modalities,
            block,
            cond_level,
        })
    }

    /// The same window plan repeated over a batch.
    pub fn repeat(&self, batch: usize) -> Blocks {
        assert_eq!(self.batch, 1, "repeat takes a single window plan");
        Blocks {
            batch,
            steps: self.steps,
            modalities: self.modalities,
            block: self.block.repeat(batch),
            cond_level: self.cond_level.repeat(batch),
        }
    }

    pub fn codes(&self) -> Vec<i32> {
        self.block.iter().map(|&b| b as i32).collect()
    }

    pub fn count(&self, kind: Block) -> usize {
        self.block.iter().filter(|&&b| b == kind).count()
    }

    /// The level matrix with targets at `target_level`: conditions at their
    /// own level, discards at K.
    pub fn levels_with_targets_at(&self, target_level: u32, k: u32, out: &mut [u32]) {
        for ((o, &b), &c) in out.iter_mut().zip(&self.block).zip(&self.cond_level) {
            *o = match b {
                Block::Condition => c,
                Block::Target => target_level,
                Block::Discard => k,
            };
        }
    }
}

/// The named presets of SPEC §4.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    Policy,
    WorldAction,
    Dynamics,
    InverseDynamics,
    StateEstimation,
}

impl Mode {
    pub const ALL: [Mode; 5] = [
        Mode::Policy,
        Mode::WorldAction,
        Mode::Dynamics,
        Mode::InverseDynamics,
        Mode::StateEstimation,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Mode::Policy => "policy",
            Mode::WorldAction => "world-action",
            Mode::Dynamics => "dynamics",
            Mode::InverseDynamics => "inverse-dynamics",
            Mode::StateEstimation => "state-estimation",
        }
    }

    pub fn parse(s: &str) -> Result<Mode> {
        match Mode::ALL.iter().find(|m| m.name() == s) {
            Some(&m) => Ok(m),
            None => bail!(
                "unknown mode '{s}' (expected policy, world-action, dynamics, inverse-dynamics or state-estimation)"
            ),
        }
    }

    /// The block of one entry with role `role` at step `t` of a window with
    /// `history` past steps.
    fn block(self, role: Role, t: usize, history: usize) -> Block {
        use Block::*;
        let past = t < history;
        match (self, role) {
            (Mode::Policy, Role::Observation) => {
                if past {
                    Condition
                } else {
                    Discard
                }
            }
            (Mode::Policy, Role::Action) => {
                if past {
                    Condition
                } else {
                    Target
                }
            }
            (Mode::Policy, Role::Privileged) => {
                if past {
                    Target
                } else {
                    Discard
                }
            }
            (Mode::Policy, Role::Reward) => Discard,
            (Mode::WorldAction, Role::Observation) => {
                if past {
                    Condition
                } else {
                    Target
                }
            }
            (Mode::WorldAction, Role::Action) => {
                if past {
                    Condition
                } else {
                    Target
                }
            }
            (Mode::WorldAction, Role::Privileged | Role::Reward) => Target,
            (Mode::Dynamics, Role::Observation) => {
                if past {
                    Condition
                } else {
                    Target
                }
            }
            (Mode::Dynamics, Role::Action) => Condition,
            (Mode::Dynamics, _) => Discard,
            (Mode::InverseDynamics, Role::Observation) => Condition,
            (Mode::InverseDynamics, Role::Action) => Target,
            (Mode::InverseDynamics, _) => Discard,
            (Mode::StateEstimation, Role::Observation) => Condition,
            (Mode::StateEstimation, Role::Privileged) => Target,
            (Mode::StateEstimation, _) => Discard,
        }
    }
}

/// A mode over a window chosen at run time, with modalities marked missing
/// (discarded everywhere) or added as targets (everywhere).
#[derive(Clone, Debug, PartialEq)]
pub struct ModeSpec {
    pub mode: Mode,
    pub history: usize,
    pub future: usize,
    pub missing: Vec<String>,
    pub targets: Vec<String>,
}

impl ModeSpec {
    pub fn new(mode: Mode, history: usize, future: usize) -> ModeSpec {
        ModeSpec {
            mode,
            history,
            future,
            missing: Vec::new(),
            targets: Vec::new(),
        }
    }

    /// The mode over a window of `steps` steps as `forcing sample` defaults
    /// it: `history` 1 (0 for an empty window), `future` the rest.
    pub fn fitting(
        mode: Mode,
        history: Option<usize>,
        future: Option<usize>,
        steps: usize,
    ) -> ModeSpec {
        let history = history.unwrap_or(steps.min(1));
        let future = future.unwrap_or(steps.saturating_sub(history));
        ModeSpec::new(mode, history, future)
    }

    pub fn steps(&self) -> usize {
        self.history + self.future
    }

    /// The `[1, T, M]` plan of one window.
    pub fn plan(&self, cfg: &Config) -> Result<Blocks> {
        let steps = self.steps();
        ensure!(
            steps > 0,
            "mode window is empty: history + future must be at least 1"
        );
        ensure!(
            steps <= cfg.max_len,
            "window of {steps} steps (history {} + future {}) exceeds the model's max_len {}",
            self.history,
            self.future,
            cfg.max_len
        );
        let m_count = cfg.n_modalities();
        let mut plan = Blocks::filled(1, steps, m_count, Block::Discard);
        for t in 0..steps {
            for (m, modality) in cfg.modalities.iter().enumerate() {
                plan.block[t * m_count + m] = self.mode.block(modality.role, t, self.history);
            }
        }
        // A fused sense is never predicted (SPEC §9): where a preset would
        // make one a target, it is discarded instead.
        if let Some(fusion) = crate::config::Fusion::resolve(cfg)? {
            for &m in &fusion.senses {
                for t in 0..steps {
                    let b = &mut plan.block[t * m_count + m];
                    if *b == Block::Target {
                        *b = Block::Discard;
                    }
                }
            }
        }
        for name in &self.targets {
            let m = cfg.modality_index(name)?;
            for t in 0..steps {
                plan.block[t * m_count + m] = Block::Target;
            }
        }
        for name in &self.missing {
            let m = cfg.modality_index(name)?;
            ensure!(
                !self.targets.contains(name),
                "modality '{name}' is both missing and a target"
            );
            for t in 0..steps {
                plan.block[t * m_count + m] = Block::Discard;
            }
        }
        Ok(plan)
    }
}

/// Refuses blocks that make a sense of `fusion` a target: a sense is only
/// ever given (condition) or missing (discard).
pub fn check_fused_senses(fusion: Option<&Fusion>, cfg: &Config, blocks: &Blocks) -> Result<()> {
    let Some(fusion) = fusion else {
        return Ok(());
    };
    let mc = blocks.modalities;
    for &m in &fusion.senses {
        if (0..blocks.block.len() / mc).any(|i| blocks.block[i * mc + m] == Block::Target) {
            bail!(
                "modality '{}' is a fused sense: its entries may be condition or discard, never target",
                cfg.modalities[m].name
            );
        }
    }
    Ok(())
}

/// The blocks of `batch` windows of `steps` steps as `forcing sample` takes
/// them: a mode's plan on every window (its history + future must equal
/// `steps`) or one block code per entry, either with optional condition
/// levels `[B, T, M]`.
pub fn sample_blocks(
    cfg: &Config,
    batch: usize,
    steps: usize,
    mode: Option<&ModeSpec>,
    codes: Option<&[i32]>,
    cond_levels: Option<&[i32]>,
) -> Result<Blocks> {
    let shape = [batch, steps, cfg.n_modalities()];
    match (mode, codes) {
        (Some(_), Some(_)) => bail!("blocks come from a block tensor or a mode, not both"),
        (None, None) => bail!("no blocks: give a block tensor or a mode"),
        (None, Some(codes)) => Blocks::from_codes(shape, codes, cond_levels, cfg.levels),
        (Some(spec), None) => {
            let plan = spec.plan(cfg)?;
            ensure!(
                spec.steps() == steps,
                "history {} + future {} must equal the input's T = {steps}",
                spec.history,
                spec.future
            );
            let plan = plan.repeat(batch);
            match cond_levels {
                Some(l) => Blocks::from_codes(shape, &plan.codes(), Some(l), cfg.levels),
                None => Ok(plan),
            }
        }
    }
}
