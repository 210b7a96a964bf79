//! The baselines of SPEC §8 / FDP §V against hand computation, on mock
//! models whose head output is a known function of their inputs.

mod common;

use common::reference::{abar, x0_eps};
use forcing::backend::{Engine, Forward};
use forcing::config::{Config, Modality, Prediction, Role};
use forcing::error::Result;
use forcing::fdp::{BaseView, ModalityGuidance, ScoreComposition};
use forcing::model::Denoiser;
use std::sync::{Arc, Mutex};

type Calls = Arc<Mutex<Vec<(Vec<f32>, Vec<u32>)>>>;

/// `o[b,t,i] = scale·x[b,t,i] + shift + 0.01·level(entry of i)`, recording
/// every call's inputs.
struct Mock {
    model: Denoiser,
    scale: f32,
    shift: f32,
    calls: Calls,
}

impl Forward for Mock {
    fn model(&self) -> &Denoiser {
        &self.model
    }

    fn forward(
        &mut self,
        x: &[f32],
        levels: &[u32],
        _b: usize,
        _s: usize,
        out: &mut [f32],
    ) -> Result<()> {
        let c = &self.model.config;
        let (dx, m) = (c.feature_dim(), c.n_modalities());
        for (r, (xr, or)) in x.chunks(dx).zip(out.chunks_mut(dx)).enumerate() {
            for (mi, span) in c.spans().into_iter().enumerate() {
                for i in span {
                    or[i] = self.scale * xr[i] + self.shift + 0.01 * levels[r * m + mi] as f32;
                }
            }
        }
        self.calls
            .lock()
            .unwrap()
            .push((x.to_vec(), levels.to_vec()));
        Ok(())
    }
}

impl Engine for Mock {
    fn as_forward(&mut self) -> &mut dyn Forward {
        self
    }

    fn device_name(&self) -> String {
        "mock".into()
    }
}

fn config(p: Prediction) -> Config {
    let m = |name: &str, dim, role| Modality {
        name: name.into(),
        dim,
        role,
        relative_to: None,
        relative_axes: Default::default(),
        bounds: None,
        image: None,
    };
    Config {
        modalities: vec![
            m("prop", 2, Role::Observation),
            m("pc", 3, Role::Observation),
            m("act", 1, Role::Action),
        ],
        d_model: 4,
        n_layers: 1,
        n_heads: 1,
        mlp_ratio: 1.0,
        level_embed_dim: 2,
        max_len: 4,
        levels: 100,
        prediction: Some(p),
        fusion: None,
        extra: Default::default(),
    }
}

fn mock(p: Prediction, scale: f32, shift: f32) -> (Box<Mock>, Calls) {
    let calls = Calls::default();
    let model = Denoiser::init(config(p), 0).unwrap();
    (
        Box::new(Mock {
            model,
            scale,
            shift,
            calls: calls.clone(),
        }),
        calls,
    )
}

/// Inputs of B=2, T=2 with a level per entry.
fn inputs() -> (Vec<f32>, Vec<u32>) {
    let x: Vec<f32> = (0..2 * 2 * 6)
        .map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.3)
        .collect();
    let levels = vec![0, 37, 100, 5, 100, 1, 60, 0, 99, 12, 50, 3];
    (x, levels)
}

/// The mock's ε̂ by SPEC §3 in f64, at the entry of feature i.
fn eps_by_hand(p: Prediction, scale: f32, shift: f32, x: &[f32], levels: &[u32]) -> Vec<f64> {
    let ab = abar(100);
    let entry = [0, 0, 1, 1, 1, 2];
    (0..x.len())
        .map(|j| {
            let (r, i) = (j / 6, j % 6);
            let k = levels[r * 3 + entry[i]];
            let o = scale as f64 * x[j] as f64 + shift as f64 + 0.01 * k as f64;
            x0_eps(p, ab[k as usize], x[j] as f64, o).1
        })
        .collect()
}

fn close(got: &[f32], want: &[f64]) {
    for (j, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (*g as f64 - w).abs() < 1e-5 * (1.0 + w.abs()),
            "value {j}: {g} vs {w}"
        );
    }
}

#[test]
fn score_composition_is_eps_base_plus_lambda_eps_other() {
    let (x, levels) = inputs();
    let (base, _) = mock(Prediction::VPrediction, 0.5, 0.1);
    let (other, _) = mock(Prediction::Sample, -0.25, 0.3);
    let mut poco = ScoreComposition::new(base, other, 0.1).unwrap();
    assert_eq!(poco.model().config.prediction(), Prediction::Epsilon);
    let mut out = vec![0.0f32; x.len()];
    poco.forward(&x, &levels, 2, 2, &mut out).unwrap();
    let eb = eps_by_hand(Prediction::VPrediction, 0.5, 0.1, &x, &levels);
    let eo = eps_by_hand(Prediction::Sample, -0.25, 0.3, &x, &levels);
    let want: Vec<f64> = eb.iter().zip(&eo).map(|(b, o)| b + 0.1 * o).collect();
    close(&out, &want);

    // Models over different modalities cannot be composed.
    let (base, _) = mock(Prediction::Epsilon, 1.0, 0.0);
    let mut cfg = config(Prediction::Epsilon);
    cfg.modalities[1].dim = 4;
    let odd = Box::new(Mock {
        model: Denoiser::init(cfg, 0).unwrap(),
        scale: 1.0,
        shift: 0.0,
        calls: Calls::default(),
    });
    let err = ScoreComposition::new(base, odd, 0.1)
        .err()
        .expect("refused")
        .to_string();
    assert!(
        err.contains("different modalities") && !err.contains('\n'),
        "{err}"
    );
}

#[test]
fn modality_guidance_mixes_the_all_and_discarded_calls() {
    let (x, levels) = inputs();
    let (inner, calls) = mock(Prediction::VPrediction, 0.5, -0.2);
    let w = 1.7f32;
    let mut cfg_g = ModalityGuidance::new(inner, &["pc".to_string()], w, 42).unwrap();
    let mut out = vec![0.0f32; x.len()];
    cfg_g.forward(&x, &levels, 2, 2, &mut out).unwrap();
    let (all, disc) = {
        let c = calls.lock().unwrap();
        assert_eq!(c.len(), 2);
        (c[0].clone(), c[1].clone())
    };
    assert_eq!(all, (x.clone(), levels.clone()));
    // The discarded call: pc (features 2..5, entry 1) is noise at level K,
    // everything else unchanged.
    for r in 0..4 {
        assert_eq!(disc.1[r * 3 + 1], 100);
        assert_eq!(disc.1[r * 3], levels[r * 3]);
        assert_eq!(disc.1[r * 3 + 2], levels[r * 3 + 2]);
        assert_eq!(disc.0[r * 6..r * 6 + 2], x[r * 6..r * 6 + 2]);
        assert_eq!(disc.0[r * 6 + 5], x[r * 6 + 5]);
        assert_ne!(disc.0[r * 6 + 2..r * 6 + 5], x[r * 6 + 2..r * 6 + 5]);
    }
    let ea = eps_by_hand(Prediction::VPrediction, 0.5, -0.2, &all.0, &all.1);
    let ed = eps_by_hand(Prediction::VPrediction, 0.5, -0.2, &disc.0, &disc.1);
    let want: Vec<f64> = ea
        .iter()
        .zip(&ed)
        .map(|(a, d)| d + w as f64 * (a - d))
        .collect();
    close(&out, &want);

    // The discard noise is drawn once per shape: the same on a second call.
    cfg_g.forward(&x, &levels, 2, 2, &mut out).unwrap();
    assert_eq!(calls.lock().unwrap()[3].0, disc.0);
    let (inner, _) = mock(Prediction::Epsilon, 1.0, 0.0);
    let err = ModalityGuidance::new(inner, &["act".into(), "pc".into(), "prop".into()], 1.0, 0)
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("every modality is hidden"), "{err}");
}

#[test]
fn base_view_feeds_zeros_at_level_k_and_keeps_the_prediction_type() {
    let (x, levels) = inputs();
    let (inner, calls) = mock(Prediction::Sample, 2.0, 0.0);
    let mut view = BaseView::new(inner, &["prop".to_string(), "act".to_string()]).unwrap();
    assert_eq!(view.model().config.prediction(), Prediction::Sample);
    let mut out = vec![0.0f32; x.len()];
    view.forward(&x, &levels, 2, 2, &mut out).unwrap();
    let (xb, lb) = calls.lock().unwrap()[0].clone();
    for r in 0..4 {
        assert_eq!(&xb[r * 6..r * 6 + 2], &[0.0, 0.0]);
        assert_eq!(xb[r * 6 + 5], 0.0);
        assert_eq!(xb[r * 6 + 2..r * 6 + 5], x[r * 6 + 2..r * 6 + 5]);
        assert_eq!(
            (lb[r * 3], lb[r * 3 + 1], lb[r * 3 + 2]),
            (100, levels[r * 3 + 1], 100)
        );
    }
}
