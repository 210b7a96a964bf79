//! The RGB camera: determinism, where world points land in the image (by a
//! pinhole projection written here, not the renderer's), image-only
//! distractors, colour shifts that keep the geometry, and size validation.

mod common;

use common::fresh_seed;
use forcing::rng::Rng;
use forcing::task::camera::{Camera, Distractor, Look, Shape, HALF_FOV_TAN, LIGHT, LOOK_AT};
use forcing::task::physics::{Block, Physics, BLOCK_HALF, BLOCK_HEIGHT, HOLE_RADIUS};
use forcing::task::sensors::CAMERA;
use std::f64::consts::PI;

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn unit(a: [f64; 3]) -> [f64; 3] {
    let n = dot(a, a).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}

/// The pinhole's axes: forward to LOOK_AT, right horizontal, up.
fn axes() -> [[f64; 3]; 3] {
    let f = unit(sub(LOOK_AT, CAMERA));
    let r = unit([f[1], -f[0], 0.0]); // f × z
    let u = [
        r[1] * f[2] - r[2] * f[1],
        r[2] * f[0] - r[0] * f[2],
        r[0] * f[1] - r[1] * f[0],
    ];
    [f, r, u]
}

/// The image plane's half width and half height at unit depth: the field of
/// view is HALF_FOV_TAN across the shorter side.
fn half_extent(w: usize, h: usize) -> (f64, f64) {
    let short = w.min(h) as f64;
    (
        HALF_FOV_TAN * w as f64 / short,
        HALF_FOV_TAN * h as f64 / short,
    )
}

/// The pixel (column, row) that world point `p` falls in, if any.
fn project(p: [f64; 3], w: usize, h: usize) -> Option<(usize, usize)> {
    let [f, r, u] = axes();
    let (ex, ey) = half_extent(w, h);
    let q = sub(p, CAMERA);
    let depth = dot(q, f);
    let x = dot(q, r) / depth / ex;
    let y = dot(q, u) / depth / ey;
    let col = (x + 1.0) / 2.0 * w as f64;
    let row = (1.0 - y) / 2.0 * h as f64;
    let inside = depth > 0.0 && (0.0..w as f64).contains(&col) && (0.0..h as f64).contains(&row);
    inside.then_some((col as usize, row as usize))
}

/// Where the ray through the centre of pixel (col, row) meets the plane z.
fn on_plane(col: usize, row: usize, w: usize, h: usize, z: f64) -> [f64; 2] {
    let [f, r, u] = axes();
    let (ex, ey) = half_extent(w, h);
    let sx = ((col as f64 + 0.5) / w as f64 * 2.0 - 1.0) * ex;
    let sy = (1.0 - (row as f64 + 0.5) / h as f64 * 2.0) * ey;
    let d: [f64; 3] = std::array::from_fn(|i| f[i] + sx * r[i] + sy * u[i]);
    let t = (z - CAMERA[2]) / d[2];
    [CAMERA[0] + t * d[0], CAMERA[1] + t * d[1]]
}

/// Pixels whose centre sees the block's top plane well inside its footprint
/// (a margin of 1 mm), whatever may stand in front.
fn top_face(block: &Block, w: usize, h: usize) -> Vec<usize> {
    let a = BLOCK_HALF - 0.001;
    (0..w * h)
        .filter(|&i| {
            let [x, y] = on_plane(i % w, i / w, w, h, BLOCK_HEIGHT);
            let (lx, ly) = block.to_local(x, y);
            lx.abs() < a && ly.abs() < a
        })
        .collect()
}

fn pixel(img: &[u8], w: usize, (col, row): (usize, usize)) -> [u8; 3] {
    let i = 3 * (row * w + col);
    [img[i], img[i + 1], img[i + 2]]
}

/// A block where `Simulator::reset` puts one, any yaw.
fn random_block(rng: &mut Rng) -> Block {
    let mut u = |a: f64, b: f64| a + (b - a) * rng.uniform();
    Block {
        x: u(0.45, 0.60),
        y: u(-0.12, 0.12),
        yaw: u(-PI, PI),
    }
}

/// A scene as `Simulator::reset` draws one: the peg anywhere in its start box.
fn random_scene(rng: &mut Rng) -> Physics {
    let block = random_block(rng);
    let mut u = |a: f64, b: f64| a + (b - a) * rng.uniform();
    let tip = [u(0.35, 0.55), u(-0.2, 0.2), u(0.12, 0.18)];
    Physics::new(block, tip, u(-0.5, 0.5))
}

fn random_camera(rng: &mut Rng) -> Camera {
    let w = 48 + rng.below(113) as usize;
    let h = 48 + rng.below(113) as usize;
    Camera::new(w, h).unwrap()
}

/// Pixels that belong to the block (its faces and the hole): those that
/// change when only the block's colour does.
fn block_mask(cam: &Camera, phys: &Physics, look: &Look) -> Vec<bool> {
    let red = cam.render(
        phys,
        &Look {
            block_rgb: [255, 0, 0],
            ..look.clone()
        },
    );
    let blue = cam.render(
        phys,
        &Look {
            block_rgb: [0, 0, 255],
            ..look.clone()
        },
    );
    red.chunks(3)
        .zip(blue.chunks(3))
        .map(|(a, b)| a != b)
        .collect()
}

#[test]
fn same_scene_same_bytes_and_the_block_moves_the_image() {
    let mut rng = Rng::new(fresh_seed("camera-determinism"));
    let phys = random_scene(&mut rng);
    let cam = random_camera(&mut rng);
    let look = Look::default()
        .shifted(rng.next_u64(), rng.uniform())
        .unwrap()
        .with_distractors(&phys.block, 4, rng.next_u64());
    let img = cam.render(&phys, &look);
    assert_eq!(img.len(), 3 * cam.width() * cam.height());
    // The same scene rebuilt from its values: equal inputs, not the same
    // objects.
    let twin = Physics::new(phys.block, phys.state.tip, phys.state.yaw);
    let again = Camera::new(cam.width(), cam.height()).unwrap();
    let look_twin = look.clone();
    assert!(
        img == again.render(&twin, &look_twin),
        "same scene, other bytes"
    );
    let mut moved = twin;
    moved.block.x += 0.01;
    assert!(
        img != cam.render(&moved, &look),
        "moving the block left the image unchanged"
    );
}

/// A fixed scene's bytes, hashed (FNV-1a): the render is the same on every
/// machine. A deliberate change to the camera's look updates the constant.
#[test]
fn fixed_scene_golden_hash() {
    let block = Block {
        x: 0.52,
        y: 0.03,
        yaw: 0.4,
    };
    let phys = Physics::new(block, [0.53, 0.05, 0.09], 0.2);
    let look = Look::default().with_distractors(&block, 3, 11);
    let img = Camera::new(64, 64).unwrap().render(&phys, &look);
    let hash = img.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    });
    assert_eq!(
        hash, 0x2ada_ccbc_06f7_b9a2,
        "render bytes changed: hash {hash:#x}"
    );
}

#[test]
fn rim_hole_and_peg_land_where_a_pinhole_puts_them() {
    let mut rng = Rng::new(fresh_seed("camera-projection"));
    for _ in 0..20 {
        let block = random_block(&mut rng);
        let cam = random_camera(&mut rng);
        let (w, h) = (cam.width(), cam.height());
        // The rim point lies towards the light from the hole and the peg the
        // other way, so the peg neither hides nor shadows the rim.
        let towards = unit([LIGHT[0], LIGHT[1], 0.0]);
        let at = |r: f64, z: f64| [block.x + r * towards[0], block.y + r * towards[1], z];
        let tip = at(-0.03, BLOCK_HEIGHT + 0.03 + 0.05 * rng.uniform());
        let phys = Physics::new(block, tip, 0.5 * (rng.uniform() - 0.5));
        let look = Look::default();
        let img = cam.render(&phys, &look);
        let rim = pixel(
            &img,
            w,
            project(at(HOLE_RADIUS + 0.008, BLOCK_HEIGHT), w, h).unwrap(),
        );
        let hole = pixel(&img, w, project(at(0.0, BLOCK_HEIGHT), w, h).unwrap());
        let peg = pixel(
            &img,
            w,
            project([tip[0], tip[1], tip[2] + 0.01], w, h).unwrap(),
        );

        // Lit block: the block colour scaled by one brightness factor.
        let ratios = std::array::from_fn::<f64, 3, _>(|i| rim[i] as f64 / look.block_rgb[i] as f64);
        let spread = ratios
            .iter()
            .fold(0.0f64, |m, r| m.max((r - ratios[0]).abs()));
        assert!(
            spread < 0.03 && ratios[0] > 0.75,
            "rim pixel {rim:?} is not the lit block colour {:?}",
            look.block_rgb
        );
        let brightest = *look.block_rgb.iter().max().unwrap() as f64;
        assert!(
            hole.iter().all(|&c| (c as f64) < 0.3 * brightest),
            "hole pixel {hole:?} is not dark"
        );
        let (lo, hi) = (*peg.iter().min().unwrap(), *peg.iter().max().unwrap());
        // Brighter than the gripper can be (0.18 of full), even in its shadow.
        assert!(
            lo > 50 && hi - lo <= 10,
            "peg pixel {peg:?} is not metallic grey"
        );
    }
}

#[test]
fn distractors_change_the_image_but_not_the_top_face() {
    let mut rng = Rng::new(fresh_seed("camera-distractors"));
    for _ in 0..10 {
        let phys = random_scene(&mut rng);
        let cam = random_camera(&mut rng);
        let (w, h) = (cam.width(), cam.height());
        let plain = Look::default();
        let seed = rng.next_u64();
        let busy = plain.clone().with_distractors(&phys.block, 8, seed);
        assert_eq!(busy.distractors.len(), 8);
        assert_eq!(busy, plain.clone().with_distractors(&phys.block, 8, seed));
        for d in &busy.distractors {
            let (reach, top) = match d.shape {
                Shape::Sphere { radius } => (radius, d.centre[2] + radius),
                Shape::Cuboid { half, .. } => (half[0].hypot(half[1]), d.centre[2] + half[2]),
            };
            let off = (d.centre[0] - phys.block.x).hypot(d.centre[1] - phys.block.y);
            assert!(
                off - reach > BLOCK_HALF * 2f64.sqrt(),
                "{d:?} overlaps the block"
            );
            assert!(top < BLOCK_HEIGHT, "{d:?} is as tall as the block");
        }
        let a = cam.render(&phys, &plain);
        let b = cam.render(&phys, &busy);
        assert!(a != b, "8 distractors left the image unchanged");
        let top = top_face(&phys.block, w, h);
        assert!(!top.is_empty(), "the block's top face is out of view");
        for &i in &top {
            assert_eq!(
                a[3 * i..3 * i + 3],
                b[3 * i..3 * i + 3],
                "top-face pixel {i} changed"
            );
        }
    }
}

#[test]
fn a_distractor_shows_where_a_pinhole_puts_it() {
    let block = Block {
        x: 0.525,
        y: 0.0,
        yaw: 0.0,
    };
    let phys = Physics::new(block, [0.6, 0.1, 0.15], 0.0);
    let ball = Distractor {
        shape: Shape::Sphere { radius: 0.02 },
        centre: [block.x, block.y - 0.08, 0.02],
        rgb: [40, 160, 220],
    };
    let look = Look {
        distractors: vec![ball],
        ..Look::default()
    };
    let cam = Camera::new(64, 64).unwrap();
    let img = cam.render(&phys, &look);
    let at = project(ball.centre, 64, 64).unwrap();
    let seen = pixel(&img, 64, at);
    assert!(
        seen[2] > seen[0] && seen[1] > seen[0],
        "the ball's centre shows {seen:?}"
    );
}

#[test]
fn shifted_recolours_the_block_but_keeps_its_pixels() {
    let mut rng = Rng::new(fresh_seed("camera-shift"));
    // Scenes with some of the top face in sight (the gripper can hide it).
    let mut seen = 0;
    for _ in 0..10 {
        let phys = random_scene(&mut rng);
        let cam = random_camera(&mut rng);
        let plain = Look::default();
        let amount = 0.3 + 0.7 * rng.uniform();
        let shifted = plain.clone().shifted(rng.next_u64(), amount).unwrap();
        assert_ne!(shifted.block_rgb, plain.block_rgb);
        let mask = block_mask(&cam, &phys, &plain);
        assert_eq!(
            mask,
            block_mask(&cam, &phys, &shifted),
            "shift moved block pixels"
        );
        let a = cam.render(&phys, &plain);
        let b = cam.render(&phys, &shifted);
        let top = top_face(&phys.block, cam.width(), cam.height());
        let visible: Vec<_> = top.into_iter().filter(|&i| mask[i]).collect();
        seen += !visible.is_empty() as usize;
        for i in visible {
            assert_ne!(
                a[3 * i..3 * i + 3],
                b[3 * i..3 * i + 3],
                "pixel {i} kept its colour"
            );
        }
    }
    assert!(
        seen >= 5,
        "the top face was in sight in only {seen} of 10 scenes"
    );
}

#[test]
fn invalid_sizes_and_amounts_are_errors() {
    for (w, h) in [
        (7, 64),
        (64, 7),
        (0, 0),
        (513, 64),
        (64, 513),
        (usize::MAX, 8),
    ] {
        let e = Camera::new(w, h).unwrap_err().to_string();
        assert!(e.contains(&format!("{w}x{h}")) && !e.contains('\n'), "{e}");
    }
    for (w, h) in [(8, 8), (512, 512), (8, 512)] {
        let cam = Camera::new(w, h).unwrap();
        assert_eq!((cam.width(), cam.height()), (w, h));
    }
    for amount in [-0.1, 1.5, f64::NAN] {
        let e = Look::default().shifted(1, amount).unwrap_err().to_string();
        assert!(e.contains("amount"), "{e}");
    }
}

/// `cargo test --release --test camera -- --ignored` writes
/// `target/camera-preview.png`: rows of scenes from a peg far above to one
/// inserted, columns default, colour-shifted and with distractors, each
/// 64×64 scaled up four times.
#[test]
#[ignore]
fn preview_png() {
    const SIDE: usize = 64;
    const ZOOM: usize = 4;
    let cam = Camera::new(SIDE, SIDE).unwrap();
    let mut rng = Rng::new(3);
    let heights = [0.15, 0.09, 0.056, 0.03];
    let tiles: Vec<Vec<Vec<u8>>> = heights
        .iter()
        .map(|&z| {
            let block = random_block(&mut rng);
            let phys = Physics::new(block, [block.x, block.y, z], 0.3);
            let looks = [
                Look::default(),
                Look::default().shifted(rng.next_u64(), 0.8).unwrap(),
                Look::default().with_distractors(&block, 5, rng.next_u64()),
            ];
            looks.iter().map(|l| cam.render(&phys, l)).collect()
        })
        .collect();
    let (w, h) = (3 * SIDE * ZOOM, heights.len() * SIDE * ZOOM);
    let mut px = vec![0u8; 3 * w * h];
    for (y, x) in (0..h).flat_map(|y| (0..w).map(move |x| (y, x))) {
        let tile = &tiles[y / (SIDE * ZOOM)][x / (SIDE * ZOOM)];
        let (ty, tx) = ((y / ZOOM) % SIDE, (x / ZOOM) % SIDE);
        let s = 3 * (ty * SIDE + tx);
        px[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&tile[s..s + 3]);
    }
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/camera-preview.png");
    let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    let mut enc = png::Encoder::new(file, w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header().unwrap().write_image_data(&px).unwrap();
    eprintln!("wrote {}", path.display());
}
