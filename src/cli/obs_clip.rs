//! `--obs-clip` of `train` and `task eval`/`dagger`: the bound, in training
//! stds, that normalised observations are clipped to (or none). One type, so
//! the two sides of a model, its training and its runtime, parse it alike.

/// A bound in stds, or `None` for `off`.
#[derive(Clone, Copy, Debug)]
pub(super) struct ObsClip(pub(super) Option<f32>);

impl ObsClip {
    pub(super) fn parse(s: &str) -> std::result::Result<ObsClip, String> {
        if s == "off" {
            return Ok(ObsClip(None));
        }
        match s.parse::<f32>() {
            Ok(v) if v > 0.0 && v.is_finite() => Ok(ObsClip(Some(v))),
            _ => Err(format!(
                "'{s}' is neither a positive number of stds nor 'off'"
            )),
        }
    }
}

impl std::fmt::Display for ObsClip {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        match self.0 {
            Some(v) => write!(f, "{v}"),
            None => f.write_str("off"),
        }
    }
}
