//! Dataset windows to model features: each step's point cloud is encoded
//! once however many windows share it, with the latents of encoding every
//! row on its own (to f32 rounding).

use forcing::data::Dataset;
use forcing::prepare;
use forcing::tokenizer::{Tokenizer, TokenizerConfig};

#[test]
fn shared_steps_are_encoded_once_with_unchanged_latents() {
    let ds = Dataset::load(
        format!("{}/tests/fixtures/fixture.toml", env!("CARGO_MANIFEST_DIR")).as_ref(),
    )
    .unwrap();
    let cfg = TokenizerConfig::from_json(
        r#"{"encoder_mlp":[8,8],"encoder_head":[4],"z":3,"decoder":[8]}"#,
    )
    .unwrap();
    let tok = Tokenizer::init(cfg, 3).unwrap();
    // Stride 1: every step appears in up to 3 windows.
    let w = ds.windows(3, 1).unwrap();
    let got = prepare::features(&ds, &w, Some(&tok)).unwrap();
    let outs = ds.out_modalities();
    let model = prepare::model_modalities(&ds, Some(&tok));
    let d_model: usize = model.iter().map(|m| m.dim).sum();
    let (mut src, mut dst) = (0, 0);
    for (o, m) in outs.iter().zip(&model) {
        for r in 0..w.batch * w.steps {
            let want = if o.points {
                tok.encode(&w.data[r * w.dim + src..][..o.dim], 1, o.dim / 3)
                    .unwrap()
            } else {
                w.data[r * w.dim + src..][..o.dim].to_vec()
            };
            // Batch size changes the matmul blocking, so only f32 rounding may differ.
            for (g, e) in got[r * d_model + dst..][..m.dim].iter().zip(&want) {
                assert!(
                    (g - e).abs() <= 1e-5 * (1.0 + e.abs()),
                    "row {r}, modality {}: {g} vs {e}",
                    m.name
                );
            }
        }
        src += o.dim;
        dst += m.dim;
    }
    assert!(
        outs.iter().any(|o| o.points),
        "the fixture has a point cloud"
    );
}
