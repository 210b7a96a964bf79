//! The named modes of SPEC §4 as block tables, written out by hand.

use forcing::config::{Config, Modality, Role};
use forcing::level::{Mode, ModeSpec};

fn cfg() -> Config {
    let m = |name: &str, role| Modality {
        name: name.into(),
        dim: 2,
        role,
        relative_to: None,
        relative_axes: Default::default(),
        bounds: None,
        image: None,
    };
    Config {
        modalities: vec![
            m("obs", Role::Observation),
            m("priv", Role::Privileged),
            m("act", Role::Action),
            m("rew", Role::Reward),
        ],
        d_model: 8,
        n_layers: 1,
        n_heads: 2,
        mlp_ratio: 2.0,
        level_embed_dim: 4,
        max_len: 6,
        levels: 1000,
        prediction: None,
        fusion: None,
        extra: Default::default(),
    }
}

/// Rows per modality, one character per step: C condition, T target, . discard.
fn table(spec: &ModeSpec) -> Vec<String> {
    let c = cfg();
    let plan = spec.plan(&c).unwrap();
    (0..c.n_modalities())
        .map(|m| {
            (0..spec.steps())
                .map(|t| ['C', 'T', '.'][plan.block[t * c.n_modalities() + m] as usize])
                .collect()
        })
        .collect()
}

#[test]
fn presets_follow_the_spec() {
    let t = |mode| table(&ModeSpec::new(mode, 2, 3));
    assert_eq!(t(Mode::Policy), ["CC...", "TT...", "CCTTT", "....."]);
    assert_eq!(t(Mode::WorldAction), ["CCTTT", "TTTTT", "CCTTT", "TTTTT"]);
    assert_eq!(t(Mode::Dynamics), ["CCTTT", ".....", "CCCCC", "....."]);
    assert_eq!(
        t(Mode::InverseDynamics),
        ["CCCCC", ".....", "TTTTT", "....."]
    );
    assert_eq!(
        t(Mode::StateEstimation),
        ["CCCCC", "TTTTT", ".....", "....."]
    );
}

#[test]
fn missing_and_extra_targets_and_run_time_horizons() {
    let mut spec = ModeSpec::new(Mode::Policy, 1, 4);
    spec.missing = vec!["obs".into()];
    spec.targets = vec!["rew".into()];
    assert_eq!(table(&spec), [".....", "T....", "CTTTT", "TTTTT"]);
    let e = ModeSpec::new(Mode::Policy, 4, 3)
        .plan(&cfg())
        .unwrap_err()
        .to_string();
    assert!(e.contains("max_len 6"), "{e}");
    let mut both = ModeSpec::new(Mode::Policy, 1, 1);
    both.missing = vec!["act".into()];
    both.targets = vec!["act".into()];
    assert!(both
        .plan(&cfg())
        .unwrap_err()
        .to_string()
        .contains("both missing and a target"));
    for name in [
        "policy",
        "world-action",
        "dynamics",
        "inverse-dynamics",
        "state-estimation",
    ] {
        assert_eq!(Mode::parse(name).unwrap().name(), name);
    }
}

#[test]
fn presets_discard_fused_senses_instead_of_targeting_them() {
    let mut c = cfg();
    c.fusion = Some(
        serde_json::from_value(
            serde_json::json!({"senses": ["obs"], "anchor": "priv", "hidden": 4, "latent": 2, "dim": 2}),
        )
        .unwrap(),
    );
    let plan = ModeSpec::new(Mode::Dynamics, 2, 3).plan(&c).unwrap();
    let row: String = (0..5)
        .map(|t| ['C', 'T', '.'][plan.block[t * 4] as usize])
        .collect();
    assert_eq!(
        row, "CC...",
        "future sense entries are discarded, not predicted"
    );
    let mut spec = ModeSpec::new(Mode::Dynamics, 2, 3);
    spec.targets = vec!["obs".into()];
    // An explicit target stays one; the sampler refuses it with a named error.
    assert_eq!(spec.plan(&c).unwrap().block[4 * 4] as usize, 1);
}
