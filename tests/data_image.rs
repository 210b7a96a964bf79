//! Camera images: the third-party fixtures (rosbags / mcap-ros2-support CDR,
//! Pillow's JPEG, PNG and resampling), random frames against a naive f64
//! resampler, bad frames, and frames written back as MCAP.

mod common;
mod data_util;

use common::fresh_seed;
use data_util::{err, fixtures, scratch, write_mcap, write_toml, Raw};
use forcing::config::ImageShape;
use forcing::data::image::{ImageSpec, Picture};
use forcing::data::msgs::{CompressedImage, Header, Image, Msg, MsgType, Time};
use forcing::data::{Dataset, McapOut, OutKind, OutModality};
use forcing::rng::Rng;
use forcing::tensors::TensorFile;

const NAMES: [&str; 10] = [
    "rgb",
    "bgra_luma",
    "mono_up",
    "mono16",
    "depth16",
    "depth32",
    "jpeg",
    "png_rgba",
    "png_palette_luma",
    "png16",
];

#[test]
fn third_party_frames_match_pillow() {
    let dir = fixtures().join("images");
    let ds = Dataset::load_with(&dir.join("images.toml"), false).unwrap();
    let mut want = TensorFile::read(&dir.join("expected.safetensors")).unwrap();
    assert_eq!(ds.episodes().len(), 2, "the LE and the BE file");
    let spans = ds.spans();
    for (m, name) in NAMES.iter().enumerate() {
        let info = &ds.modality_info()[m];
        assert_eq!(info.name, *name);
        let (shape, expected) = want.take_f32(name, &[Some(3), None]).unwrap();
        assert_eq!(info.dim, shape[1], "{name}");
        let shape = info.image.expect("an image modality has a shape");
        assert_eq!(shape.channels * shape.width * shape.height, info.dim);
        assert_eq!(shape.depth, name.starts_with("depth"), "{name}");
        for ep in ds.episodes() {
            assert_eq!(ep.ticks.len(), 3, "{}", ep.path.display());
            for k in 0..3 {
                let got = &ep.data[k * ds.dim()..][spans[m].clone()];
                let exp = &expected[k * info.dim..(k + 1) * info.dim];
                let diff: Vec<f32> = got.iter().zip(exp).map(|(a, b)| (a - b).abs()).collect();
                let max = diff.iter().cloned().fold(0.0, f32::max);
                let mean = diff.iter().sum::<f32>() / diff.len() as f32;
                if *name == "jpeg" {
                    // Pillow's libjpeg and zune-jpeg round their IDCTs and
                    // chroma upsampling differently: a few levels, not more.
                    assert!(
                        mean < 1.5 / 255.0 && max < 8.0 / 255.0,
                        "{name} frame {k}: mean {mean} max {max}"
                    );
                } else {
                    let tol = 2e-6 * (1.0 + exp.iter().cloned().fold(0.0, f32::max));
                    assert!(max < tol, "{name} frame {k}: max |Δ| {max}");
                }
            }
        }
    }
}

/// PIL's antialiased bilinear filter written out in f64, two-dimensional:
/// output (i, j) = Σ w_y(i, y) w_x(j, x) src(y, x), each weight a triangle of
/// half-width max(scale, 1) around the output pixel's centre, normalised.
fn naive_resize(src: &[f64], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<f64> {
    let weights = |s: usize, d: usize| -> Vec<Vec<f64>> {
        let scale = s as f64 / d as f64;
        let support = scale.max(1.0);
        (0..d)
            .map(|i| {
                let centre = (i as f64 + 0.5) * scale;
                let w: Vec<f64> = (0..s)
                    .map(|j| (1.0 - ((j as f64 + 0.5 - centre) / support).abs()).max(0.0))
                    .collect();
                let total: f64 = w.iter().sum();
                w.into_iter().map(|v| v / total).collect()
            })
            .collect()
    };
    let (wx, wy) = (weights(sw, dw), weights(sh, dh));
    let mut out = vec![0.0; dw * dh];
    for i in 0..dh {
        for j in 0..dw {
            for y in 0..sh {
                for x in 0..sw {
                    out[i * dw + j] += wy[i][y] * wx[j][x] * src[y * sw + x];
                }
            }
        }
    }
    out
}

fn header() -> Header {
    Header {
        stamp: Time::from_nanos(1_700_000_000_000_000_000),
        frame_id: "cam".into(),
    }
}

#[test]
fn random_frames_match_a_naive_resampler() {
    let seed = fresh_seed("random_frames_match_a_naive_resampler");
    let mut rng = Rng::new(seed);
    for case in 0..40 {
        let (w, h) = (1 + rng.below(40) as usize, 1 + rng.below(30) as usize);
        let (enc, bpp) = [
            ("rgb8", 3),
            ("bgr8", 3),
            ("rgba8", 4),
            ("bgra8", 4),
            ("mono8", 1),
        ][rng.below(5) as usize];
        let pad = rng.below(5) as usize;
        let step = w * bpp + pad;
        let data: Vec<u8> = (0..step * h).map(|_| rng.below(256) as u8).collect();
        let msg = Image {
            header: header(),
            height: h as u32,
            width: w as u32,
            encoding: enc.into(),
            is_bigendian: rng.below(2) as u8,
            step: step as u32,
            data: data.clone(),
        };
        let (cx, cy) = (rng.below(w as u64) as usize, rng.below(h as u64) as usize);
        let (cw, ch) = (
            1 + rng.below((w - cx) as u64) as usize,
            1 + rng.below((h - cy) as u64) as usize,
        );
        let crop = (rng.below(2) == 1).then(|| vec![cx, cy, cw, ch]);
        let (cx, cy, cw, ch) = match &crop {
            Some(_) => (cx, cy, cw, ch),
            None => (0, 0, w, h),
        };
        let channels = [None, Some(1), Some(3)][rng.below(3) as usize];
        let (dw, dh) = (1 + rng.below(24) as usize, 1 + rng.below(24) as usize);
        let mut spec = ImageSpec::new(Some(dw), Some(dh), channels, crop).unwrap();
        // The source as RGB or mono in [0, 1], read by the test's own indexing.
        let colour = bpp > 1;
        let px = |y: usize, x: usize, c: usize| -> f64 {
            let at = y * step + x * bpp;
            let c = if enc.starts_with("bgr") { 2 - c } else { c };
            data[at + if colour { c } else { 0 }] as f64 / 255.0
        };
        let c_out = channels.unwrap_or(if colour { 3 } else { 1 });
        let mut want = vec![];
        for c in 0..c_out {
            let plane: Vec<f64> = (0..ch * cw)
                .map(|i| {
                    let (y, x) = (cy + i / cw, cx + i % cw);
                    match (colour, c_out) {
                        (true, 1) => {
                            0.299 * px(y, x, 0) + 0.587 * px(y, x, 1) + 0.114 * px(y, x, 2)
                        }
                        (true, _) => px(y, x, c),
                        (false, _) => px(y, x, 0),
                    }
                })
                .collect();
            want.extend(naive_resize(&plane, cw, ch, dw, dh));
        }
        // Poisoned: what extract appends must replace nothing before it.
        let mut out = vec![f32::NAN; 3];
        spec.extract(&Picture::from_image(&msg).unwrap(), &mut out)
            .unwrap();
        assert!(out[..3].iter().all(|v| v.is_nan()));
        assert_eq!(out.len() - 3, want.len(), "case {case}");
        let max = out[3..]
            .iter()
            .zip(&want)
            .map(|(a, b)| (*a as f64 - b).abs())
            .fold(0.0, f64::max);
        assert!(
            max < 1e-5,
            "case {case}: {enc} {w}×{h} crop {cx},{cy},{cw},{ch} → {dw}×{dh}×{c_out}: {max}"
        );
        assert_eq!(spec.dim(), Some(want.len()));
    }
}

#[test]
fn sixteen_bit_and_float_pixels_follow_their_byte_order() {
    let values = [0u16, 1, 1000, 65535];
    for big in [false, true] {
        let data: Vec<u8> = values
            .iter()
            .flat_map(|v| {
                if big {
                    v.to_be_bytes()
                } else {
                    v.to_le_bytes()
                }
            })
            .collect();
        for (enc, scale, depth) in [("mono16", 65535.0, false), ("16UC1", 1000.0, true)] {
            let msg = Image {
                header: header(),
                height: 2,
                width: 2,
                encoding: enc.into(),
                is_bigendian: big as u8,
                step: 4,
                data: data.clone(),
            };
            let p = Picture::from_image(&msg).unwrap();
            assert_eq!(p.depth, depth);
            let want: Vec<f32> = values.iter().map(|&v| v as f32 / scale).collect();
            assert_eq!(p.values, want, "{enc} big-endian {big}");
        }
        let floats = [0.5f32, f32::NAN, f32::INFINITY, 2.25];
        let data: Vec<u8> = floats
            .iter()
            .flat_map(|v| {
                if big {
                    v.to_be_bytes()
                } else {
                    v.to_le_bytes()
                }
            })
            .collect();
        let msg = Image {
            header: header(),
            height: 1,
            width: 4,
            encoding: "32FC1".into(),
            is_bigendian: big as u8,
            step: 16,
            data,
        };
        assert_eq!(
            Picture::from_image(&msg).unwrap().values,
            [0.5, 0.0, 0.0, 2.25]
        );
    }
}

fn raw(w: u32, h: u32, enc: &str, step: u32, data: Vec<u8>) -> Image {
    Image {
        header: header(),
        height: h,
        width: w,
        encoding: enc.into(),
        is_bigendian: 0,
        step,
        data,
    }
}

fn compressed(format: &str, data: Vec<u8>) -> CompressedImage {
    CompressedImage {
        header: header(),
        format: format.into(),
        data,
    }
}

#[test]
fn bad_frames_and_options_are_refused_in_one_line() {
    let cases: Vec<(String, &str)> = vec![
        (
            err(Picture::from_image(&raw(2, 2, "yuv422", 4, vec![0; 8]))),
            "encoding 'yuv422'",
        ),
        (
            err(Picture::from_image(&raw(4, 2, "rgb8", 11, vec![0; 24]))),
            "step 11 is shorter",
        ),
        (
            err(Picture::from_image(&raw(4, 2, "rgb8", 12, vec![0; 23]))),
            "outside its 23 data bytes",
        ),
        (
            // Declared far past the cap with 16 bytes of data: refused
            // before anything is allocated for it.
            err(Picture::from_image(&raw(
                u32::MAX,
                u32::MAX,
                "mono8",
                u32::MAX,
                vec![0; 16],
            ))),
            "larger than the",
        ),
        (
            err(Picture::from_image(&raw(0, 2, "mono8", 0, vec![]))),
            "0 × 2 pixels",
        ),
        (
            err(Picture::from_compressed(&compressed(
                "jpeg",
                b"GIF89a....".to_vec(),
            ))),
            "neither a JPEG nor a PNG",
        ),
        (
            err(Picture::from_compressed(&compressed(
                "16UC1; compressedDepth png",
                b"\x89PNG\r\n\x1a\n".to_vec(),
            ))),
            "compressedDepth",
        ),
        (
            err(Picture::from_compressed(&compressed(
                "jpeg",
                vec![0xFF, 0xD8, 0xFF, 0xE0, 0, 16],
            ))),
            "JPEG",
        ),
        (
            err(Picture::from_compressed(&compressed(
                "png",
                b"\x89PNG\r\n\x1a\n\0\0".to_vec(),
            ))),
            "PNG",
        ),
        (
            err(ImageSpec::new(None, Some(4), None, None)),
            "needs 'width' and 'height'",
        ),
        (
            err(ImageSpec::new(Some(4), Some(5000), None, None)),
            "must be 1 to 1024",
        ),
        (
            err(ImageSpec::new(Some(4), Some(4), Some(2), None)),
            "'channels' must be 1 or 3",
        ),
        (
            err(ImageSpec::new(Some(4), Some(4), None, Some(vec![1, 2, 3]))),
            "got 3 values",
        ),
        (
            err(ImageSpec::new(
                Some(4),
                Some(4),
                None,
                Some(vec![0, 0, 0, 3]),
            )),
            "positive",
        ),
    ];
    for (msg, want) in &cases {
        assert!(msg.contains(want), "{msg:?} should mention {want:?}");
        assert!(!msg.contains('\n'), "{msg:?} is one line");
    }
    let pic = Picture::from_image(&raw(4, 3, "16UC1", 8, vec![1; 24])).unwrap();
    let mut spec = ImageSpec::new(Some(2), Some(2), Some(3), None).unwrap();
    assert!(err(spec.extract(&pic, &mut vec![])).contains("depth image has one channel"));
    let mut spec = ImageSpec::new(Some(2), Some(2), None, Some(vec![2, 1, 3, 2])).unwrap();
    assert!(err(spec.extract(&pic, &mut vec![])).contains("outside the 4 × 3 image"));
    let mut spec = ImageSpec::new(Some(2), Some(2), None, None).unwrap();
    spec.extract(&pic, &mut vec![]).unwrap();
    let mono = Picture::from_image(&raw(4, 3, "mono8", 4, vec![1; 12])).unwrap();
    assert!(err(spec.extract(&mono, &mut vec![])).contains("first frame was depth"));
    // A 4K frame is within the cap.
    let uhd = raw(3840, 2160, "mono8", 3840, vec![0; 3840 * 2160]);
    assert_eq!(Picture::from_image(&uhd).unwrap().values.len(), 3840 * 2160);
}

/// A TOML with one image modality on `/cam`.
fn camera_toml(extra: &str) -> String {
    format!(
        "rate_hz = 10\nepisodes = [\"*.mcap\"]\n[[modality]]\nname = \"cam\"\nrole = \"observation\"\ntopic = \"/cam\"\n{extra}\n"
    )
}

#[test]
fn options_that_do_not_fit_the_type_are_refused() {
    let dir = scratch("image-options");
    let frame = raw(4, 2, "rgb8", 12, vec![7; 24]);
    write_mcap(
        &dir.join("a.mcap"),
        &[Raw::new(
            "/cam",
            MsgType::Image,
            5_000_000_000,
            Msg::Image(frame).encode(true),
        )],
    );
    let e = err(Dataset::load_with(
        &write_toml(&dir, &camera_toml("points = 3")),
        false,
    ));
    assert!(
        e.contains("'points' applies to sensor_msgs/msg/PointCloud2"),
        "{e}"
    );
    let e = err(Dataset::load_with(
        &write_toml(&dir, &camera_toml("")),
        false,
    ));
    assert!(
        e.contains("needs 'width' and 'height'") && e.contains("modality 'cam'"),
        "{e}"
    );
    let ds = Dataset::load_with(
        &write_toml(&dir, &camera_toml("width = 2\nheight = 1")),
        false,
    )
    .unwrap();
    assert_eq!(ds.dim(), 6);
    assert!(ds.episodes()[0]
        .data
        .iter()
        .all(|&v| (v - 7.0 / 255.0).abs() < 1e-7));
    let e = err(forcing::data::features::Extractor::new(
        MsgType::WrenchStamped,
        None,
        None,
        None,
        &forcing::data::features::ImageOptions {
            width: Some(3),
            ..Default::default()
        },
    ));
    assert!(e.contains("apply to sensor_msgs/msg/Image"), "{e}");
}

#[test]
fn frames_written_as_mcap_read_back() {
    let seed = fresh_seed("frames_written_as_mcap_read_back");
    let mut rng = Rng::new(seed);
    let dir = scratch("image-roundtrip");
    for (channels, depth) in [(3, false), (1, false), (1, true)] {
        let (w, h) = (2 + rng.below(9) as usize, 2 + rng.below(9) as usize);
        let shape = ImageShape {
            width: w,
            height: h,
            channels,
            depth,
        };
        let dim = channels * w * h;
        // One window of three steps; intensities on the byte grid so rgb8
        // and mono8 carry them exactly.
        let x: Vec<f32> = (0..3 * dim)
            .map(|_| {
                if depth {
                    rng.uniform() as f32 * 3.0
                } else {
                    rng.below(256) as f32 / 255.0
                }
            })
            .collect();
        let stamps: Vec<u64> = (0..3).map(|i| 5_000_000_000 + i * 100_000_000).collect();
        let mut out = McapOut::new().unwrap();
        let modality = OutModality {
            name: "cam".into(),
            dim,
            kind: OutKind::Image(shape),
        };
        out.predictions(&[modality], &stamps, 3, &x).unwrap();
        let path = dir.join("pred.mcap");
        out.finish(&path).unwrap();
        let toml = format!(
            "rate_hz = 10\nepisodes = [\"pred.mcap\"]\n[[modality]]\nname = \"cam\"\nrole = \"observation\"\ntopic = \"/forcing/prediction/cam\"\nwidth = {w}\nheight = {h}\n"
        );
        let ds = Dataset::load_with(&write_toml(&dir, &toml), false).unwrap();
        assert_eq!(ds.modality_info()[0].image, Some(shape));
        let got = &ds.episodes()[0].data;
        assert_eq!(got.len(), 3 * dim);
        let max = got
            .iter()
            .zip(&x)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(max <= 1e-6, "{channels} channels, depth {depth}: {max}");
    }
}
