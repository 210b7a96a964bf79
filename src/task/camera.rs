//! A fixed RGB camera over the insertion scene: a CPU ray caster with one
//! ray per pixel centre through a pinhole at the depth camera's optical
//! centre (`sensors::CAMERA`), aimed at the middle of the blocks' placement
//! range. It draws the table (z = 0, a wood-like grain so the image has
//! texture), the block with its blind hole (dark inside, so the hole reads
//! as a dark disc from above), the metallic peg and the dark gripper box
//! around its top, plus optional coloured distractors that exist in the
//! image only: they never touch the physics or the point clouds.
//!
//! Shading is Lambertian under one directional light plus ambient, with
//! cast shadows and a specular highlight on the peg. Rendering is
//! deterministic: f64 arithmetic with + − × ÷ and sqrt only per pixel (one
//! `sin_cos` per yawed object per frame) and no randomness, so the same
//! scene gives the same bytes on every machine. A 64×64 frame takes about
//! 0.4 ms on one core in release, 0.5 ms with four distractors (measured
//! with `std::time::Instant` over 1000 frames on an AMD EPYC core).

use super::physics::{
    cross, dot, Block, PegState, Physics, BLOCK_HALF, BLOCK_HEIGHT, HOLE_DEPTH, HOLE_RADIUS,
    PEG_LENGTH, PEG_RADIUS,
};
use super::sensors::{CAMERA, GRIPPER_HALF, GRIPPER_LIFT};
use crate::data::msgs::{Header, Image};
use crate::ensure;
use crate::error::Result;
use crate::rng::Rng;

/// Where the optical axis points: the centre of the range `Simulator::reset`
/// places blocks in, at the height of the block's top face, so every block
/// pose and a peg approaching from above stay in view.
pub const LOOK_AT: [f64; 3] = [0.525, 0.0, BLOCK_HEIGHT];
/// Tangent of half the field of view across the image's shorter side
/// (≈ 34.4° in all), so every image shape shows at least what a square one
/// does. Given as the tangent so no libm call enters the projection.
pub const HALF_FOV_TAN: f64 = 0.31;
/// Unit vector towards the light: above, from the camera's side and left,
/// so the faces the camera sees are lit and shadows fall behind objects.
pub const LIGHT: [f64; 3] = [-0.304_06, -0.390_93, 0.868_74];
/// Smallest and largest image side (pixels).
pub const MIN_SIDE: usize = 8;
pub const MAX_SIDE: usize = 512;

const AMBIENT: f64 = 0.35;
const DIFFUSE: f64 = 0.65;
/// The peg's highlight: strength and Blinn–Phong exponent (a power of two,
/// taken by repeated squaring).
const SPECULAR: f64 = 0.45;
const SHININESS_SQUARINGS: u32 = 5;
/// Brightness of the hole's inside relative to the block colour, at the
/// mouth and at the floor: little light reaches into a deep narrow bore.
const HOLE_MOUTH: f64 = 0.22;
const HOLE_FLOOR: f64 = 0.08;
const PEG_RGB: [f64; 3] = [0.64, 0.65, 0.67];
const GRIPPER_RGB: [f64; 3] = [0.16, 0.16, 0.18];
/// Colour of a ray that misses the table (none does at this pose).
const BACKGROUND: [f64; 3] = [0.0, 0.0, 0.0];
/// Smallest ray parameter that counts as a hit, and how far a shadow ray
/// starts off its surface, so a surface never shadows itself.
const EPS: f64 = 1e-9;
const SHADOW_OFFSET: f64 = 1e-7;
/// Distractors: size range (sphere radius, box half side, m) and a box's
/// half height, both at most 2 cm so every distractor stays below the
/// block's top face (5 cm); clearance from the block's circumscribed circle,
/// and how far from the block's centre they may lie along x and y.
const PROP_SIZE: (f64, f64) = (0.008, 0.02);
const PROP_HALF_HEIGHT: (f64, f64) = (0.006, 0.02);
const PROP_CLEARANCE: f64 = 0.005;
const PROP_SPREAD: f64 = 0.14;

/// The image size, MIN_SIDE to MAX_SIDE pixels a side (checked by `new`);
/// `render` gives `width × height × 3` bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Camera {
    width: usize,
    height: usize,
}

/// One rendered image: `height` rows of `width` pixels of (r, g, b) bytes,
/// top row first.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

impl Frame {
    /// The frame as a `sensor_msgs/msg/Image` (`rgb8`), as `task generate`
    /// records it and the runtime decodes it.
    pub fn to_image(&self, header: Header) -> Image {
        Image {
            header,
            height: self.height as u32,
            width: self.width as u32,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: (self.width * 3) as u32,
            data: self.rgb.clone(),
        }
    }
}

/// A distractor's geometry about its centre.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    Sphere { radius: f64 },
    Cuboid { half: [f64; 3], yaw: f64 },
}

/// An object drawn in the image only, at `centre` (world frame, m): it
/// casts shadows and hides what is behind it, but nothing collides with it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Distractor {
    pub shape: Shape,
    pub centre: [f64; 3],
    pub rgb: [u8; 3],
}

/// The scene's appearance: base colours and image-only distractors.
#[derive(Clone, Debug, PartialEq)]
pub struct Look {
    pub block_rgb: [u8; 3],
    pub table_rgb: [u8; 3],
    pub distractors: Vec<Distractor>,
}

impl Default for Look {
    /// A muted orange block on a grey-brown table.
    fn default() -> Self {
        Look {
            block_rgb: [200, 118, 58],
            table_rgb: [136, 120, 102],
            distractors: vec![],
        }
    }
}

impl Look {
    /// The block and table colours shifted in hue, saturation and
    /// brightness, deterministically from `seed`. The shifts scale with
    /// `amount` in [0, 1]: at 1 the hue turns by 36° to 180° and brightness
    /// changes by 10 % to 40 %, never less, so a full shift always shows.
    pub fn shifted(self, seed: u64, amount: f64) -> Result<Look> {
        ensure!(
            (0.0..=1.0).contains(&amount),
            "colour shift amount must be in [0, 1], got {amount}"
        );
        let mut rng = Rng::new(seed);
        let block_rgb = shift(self.block_rgb, amount, &mut rng);
        let table_rgb = shift(self.table_rgb, amount, &mut rng);
        Ok(Look {
            block_rgb,
            table_rgb,
            ..self
        })
    }

    /// `n` more distractors of random shape, size and colour, resting on the
    /// table around `block`, deterministically from `seed`. Each stays clear
    /// of the block's footprint and is lower than its top face, so it never
    /// hides or shadows the top face (the camera and the light are above it).
    pub fn with_distractors(mut self, block: &Block, n: usize, seed: u64) -> Look {
        let mut rng = Rng::new(seed);
        let more = (0..n).map(|_| random_distractor(block, &mut rng));
        self.distractors.extend(more);
        self
    }
}

fn random_distractor(block: &Block, rng: &mut Rng) -> Distractor {
    let mut u = |a: f64, b: f64| a + (b - a) * rng.uniform();
    let size = u(PROP_SIZE.0, PROP_SIZE.1);
    let (shape, reach, lift) = if u(0.0, 1.0) < 0.5 {
        (Shape::Sphere { radius: size }, size, size)
    } else {
        let half = [
            size,
            u(PROP_SIZE.0, PROP_SIZE.1),
            u(PROP_HALF_HEIGHT.0, PROP_HALF_HEIGHT.1),
        ];
        let yaw = u(-std::f64::consts::PI, std::f64::consts::PI);
        let reach = (half[0] * half[0] + half[1] * half[1]).sqrt();
        (Shape::Cuboid { half, yaw }, reach, half[2])
    };
    let clear = BLOCK_HALF * std::f64::consts::SQRT_2 + reach + PROP_CLEARANCE;
    // Rejection in a square around the block: uniform over the allowed area
    // without trigonometry.
    let (dx, dy) = loop {
        let (dx, dy) = (u(-PROP_SPREAD, PROP_SPREAD), u(-PROP_SPREAD, PROP_SPREAD));
        if dx * dx + dy * dy > clear * clear {
            break (dx, dy);
        }
    };
    let rgb = hsv_to_rgb(u(0.0, 1.0), u(0.5, 0.9), u(0.45, 0.9));
    Distractor {
        shape,
        centre: [block.x + dx, block.y + dy, lift],
        rgb,
    }
}

/// One colour shifted by at least a tenth of `amount` in hue (turns) and
/// brightness (relative), in a random direction.
fn shift(rgb: [u8; 3], amount: f64, rng: &mut Rng) -> [u8; 3] {
    let mut signed = |lo: f64, hi: f64| {
        let m = lo + (hi - lo) * rng.uniform();
        if rng.uniform() < 0.5 {
            -m
        } else {
            m
        }
    };
    let [h, s, v] = rgb_to_hsv(rgb);
    let h = (h + amount * signed(0.1, 0.5)).rem_euclid(1.0);
    let s = (s * (1.0 + amount * signed(0.0, 0.3))).clamp(0.0, 1.0);
    let v = (v * (1.0 + amount * signed(0.1, 0.4))).clamp(0.0, 1.0);
    hsv_to_rgb(h, s, v)
}

/// Hue (in turns), saturation and value, each in [0, 1].
fn rgb_to_hsv(rgb: [u8; 3]) -> [f64; 3] {
    let [r, g, b] = rgb_f64(rgb);
    let max = r.max(g).max(b);
    let delta = max - r.min(g).min(b);
    if delta == 0.0 {
        return [0.0, 0.0, max];
    }
    let sector = if max == r {
        (g - b) / delta
    } else if max == g {
        2.0 + (b - r) / delta
    } else {
        4.0 + (r - g) / delta
    };
    [(sector / 6.0).rem_euclid(1.0), delta / max, max]
}

fn hsv_to_rgb(h: f64, s: f64, v: f64) -> [u8; 3] {
    let sector = h.rem_euclid(1.0) * 6.0;
    let i = sector.floor();
    let f = sector - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    // A hue that rounds up to a whole turn is sector 6, the same as 0.
    let rgb = match i as u8 % 6 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    };
    rgb.map(quantise)
}

fn quantise(c: f64) -> u8 {
    (c.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn scale(a: [f64; 3], k: f64) -> [f64; 3] {
    [a[0] * k, a[1] * k, a[2] * k]
}

fn normalise(a: [f64; 3]) -> [f64; 3] {
    scale(a, 1.0 / dot(a, a).sqrt())
}

fn rgb_f64(rgb: [u8; 3]) -> [f64; 3] {
    rgb.map(|c| c as f64 / 255.0)
}

/// Whether the ray o + t·d, t ≥ 0, certainly misses the ball (c, r): the
/// cheap test that spares most rays the exact one, as most see only table.
fn misses(c: [f64; 3], r: f64, o: [f64; 3], d: [f64; 3]) -> bool {
    let oc = sub(c, o);
    let b = dot(oc, d);
    let outside = dot(oc, oc) - r * r;
    // Outside the ball, and it lies behind or the line passes wide of it.
    outside > 0.0 && (b < 0.0 || b * b < outside * dot(d, d))
}

/// A yawed box: centre, yaw as cosine and sine, half sizes, and the radius
/// of its bounding ball.
struct Obb {
    c: [f64; 3],
    cos: f64,
    sin: f64,
    half: [f64; 3],
    reach: f64,
}

/// Where a line enters and leaves a box (local frame), and the entry face:
/// its axis and the sign of its outward normal along it.
struct Slabs {
    enter: f64,
    exit: f64,
    axis: usize,
    sign: f64,
}

impl Obb {
    fn new(c: [f64; 3], yaw: f64, half: [f64; 3]) -> Obb {
        let (sin, cos) = yaw.sin_cos();
        let reach = dot(half, half).sqrt();
        Obb {
            c,
            cos,
            sin,
            half,
            reach,
        }
    }

    fn to_local(&self, v: [f64; 3]) -> [f64; 3] {
        [
            self.cos * v[0] + self.sin * v[1],
            -self.sin * v[0] + self.cos * v[1],
            v[2],
        ]
    }

    fn to_world(&self, v: [f64; 3]) -> [f64; 3] {
        [
            self.cos * v[0] - self.sin * v[1],
            self.sin * v[0] + self.cos * v[1],
            v[2],
        ]
    }

    /// The ray in the box's frame (origin relative to its centre).
    fn local_ray(&self, o: [f64; 3], d: [f64; 3]) -> ([f64; 3], [f64; 3]) {
        (self.to_local(sub(o, self.c)), self.to_local(d))
    }

    fn slabs(&self, o: [f64; 3], d: [f64; 3]) -> Option<Slabs> {
        let mut s = Slabs {
            enter: f64::NEG_INFINITY,
            exit: f64::INFINITY,
            axis: 0,
            sign: 1.0,
        };
        for i in 0..3 {
            if d[i].abs() < 1e-15 {
                if o[i].abs() > self.half[i] {
                    return None;
                }
                continue;
            }
            let (a, b) = ((-self.half[i] - o[i]) / d[i], (self.half[i] - o[i]) / d[i]);
            if a.min(b) > s.enter {
                s.enter = a.min(b);
                s.axis = i;
                s.sign = if d[i] > 0.0 { -1.0 } else { 1.0 };
            }
            s.exit = s.exit.min(a.max(b));
        }
        (s.enter <= s.exit).then_some(s)
    }

    /// The first hit from outside: ray parameter and world normal.
    fn hit(&self, o: [f64; 3], d: [f64; 3]) -> Option<(f64, [f64; 3])> {
        if misses(self.c, self.reach, o, d) {
            return None;
        }
        let (ol, dl) = self.local_ray(o, d);
        let s = self.slabs(ol, dl).filter(|s| s.enter > EPS)?;
        let mut n = [0.0; 3];
        n[s.axis] = s.sign;
        Some((s.enter, self.to_world(n)))
    }

    /// Whether the ray meets the box, counting an origin inside it (a peg
    /// point down in the bore is in the block's shadow).
    fn blocks(&self, o: [f64; 3], d: [f64; 3]) -> bool {
        if misses(self.c, self.reach, o, d) {
            return false;
        }
        let (ol, dl) = self.local_ray(o, d);
        self.slabs(ol, dl).is_some_and(|s| s.exit > EPS)
    }
}

/// The first hit from outside of a vertical capped cylinder from `base` up
/// `len`: ray parameter and normal.
fn cylinder_hit(
    base: [f64; 3],
    radius: f64,
    len: f64,
    o: [f64; 3],
    d: [f64; 3],
) -> Option<(f64, [f64; 3])> {
    // radius + len/2 bounds the cylinder without a square root.
    let centre = [base[0], base[1], base[2] + 0.5 * len];
    if misses(centre, radius + 0.5 * len, o, d) {
        return None;
    }
    let (ox, oy) = (o[0] - base[0], o[1] - base[1]);
    let mut best = None;
    let a = d[0] * d[0] + d[1] * d[1];
    if a > 1e-18 {
        let b = ox * d[0] + oy * d[1];
        let c = ox * ox + oy * oy - radius * radius;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            let z = o[2] + t * d[2] - base[2];
            if t > EPS && (0.0..=len).contains(&z) {
                let n = [(ox + t * d[0]) / radius, (oy + t * d[1]) / radius, 0.0];
                best = Some((t, n));
            }
        }
    }
    if d[2] != 0.0 {
        // Only the cap facing the ray can be its first hit.
        let (z, nz) = if d[2] > 0.0 {
            (base[2], -1.0)
        } else {
            (base[2] + len, 1.0)
        };
        let t = (z - o[2]) / d[2];
        let (x, y) = (ox + t * d[0], oy + t * d[1]);
        let closer = best.is_none_or(|(tb, _)| t < tb);
        if t > EPS && closer && x * x + y * y <= radius * radius {
            best = Some((t, [0.0, 0.0, nz]));
        }
    }
    best
}

fn sphere_hit(c: [f64; 3], radius: f64, o: [f64; 3], d: [f64; 3]) -> Option<(f64, [f64; 3])> {
    let oc = sub(o, c);
    let a = dot(d, d);
    let b = dot(oc, d);
    let disc = b * b - a * (dot(oc, oc) - radius * radius);
    if disc < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / a;
    (t > EPS).then(|| (t, scale(sub(add(o, scale(d, t)), c), 1.0 / radius)))
}

/// What a ray hit, for shading.
#[derive(Clone, Copy)]
enum Surface {
    Table,
    Block,
    /// Inside the hole, at this fraction of its depth below the mouth.
    Hole(f64),
    Peg,
    Gripper,
    Prop(usize),
}

struct Hit {
    t: f64,
    /// Outward unit normal (unused inside the hole, shaded by depth alone).
    n: [f64; 3],
    surface: Surface,
}

fn tagged(hit: Option<(f64, [f64; 3])>, surface: Surface) -> Option<Hit> {
    hit.map(|(t, n)| Hit { t, n, surface })
}

fn closer(best: Option<Hit>, other: Option<Hit>) -> Option<Hit> {
    match (best, other) {
        (Some(b), Some(o)) => Some(if o.t < b.t { o } else { b }),
        (b, o) => b.or(o),
    }
}

/// A distractor ready for ray tests.
enum Prop {
    Sphere([f64; 3], f64),
    Cuboid(Obb),
}

impl Prop {
    fn new(d: &Distractor) -> Prop {
        match d.shape {
            Shape::Sphere { radius } => Prop::Sphere(d.centre, radius),
            Shape::Cuboid { half, yaw } => Prop::Cuboid(Obb::new(d.centre, yaw, half)),
        }
    }

    fn hit(&self, o: [f64; 3], d: [f64; 3]) -> Option<(f64, [f64; 3])> {
        match self {
            Prop::Sphere(c, r) => sphere_hit(*c, *r, o, d),
            Prop::Cuboid(b) => b.hit(o, d),
        }
    }

    fn blocks(&self, o: [f64; 3], d: [f64; 3]) -> bool {
        match self {
            Prop::Sphere(..) => self.hit(o, d).is_some(),
            Prop::Cuboid(b) => b.blocks(o, d),
        }
    }
}

/// One frame's geometry and colours, set up once per render.
struct Scene {
    block: Obb,
    tip: [f64; 3],
    gripper: Obb,
    /// The distractors and their colours.
    props: Vec<(Prop, [f64; 3])>,
    block_rgb: [f64; 3],
    table_rgb: [f64; 3],
}

impl Scene {
    fn new(block: &Block, peg: &PegState, look: &Look) -> Scene {
        let h = 0.5 * BLOCK_HEIGHT;
        let grip_z = peg.tip[2] + PEG_LENGTH + GRIPPER_LIFT;
        Scene {
            block: Obb::new(
                [block.x, block.y, h],
                block.yaw,
                [BLOCK_HALF, BLOCK_HALF, h],
            ),
            tip: peg.tip,
            gripper: Obb::new([peg.tip[0], peg.tip[1], grip_z], peg.yaw, GRIPPER_HALF),
            props: look
                .distractors
                .iter()
                .map(|d| (Prop::new(d), rgb_f64(d.rgb)))
                .collect(),
            block_rgb: rgb_f64(look.block_rgb),
            table_rgb: rgb_f64(look.table_rgb),
        }
    }

    fn trace(&self, o: [f64; 3], d: [f64; 3]) -> Option<Hit> {
        let table = (d[2] < 0.0).then(|| (-o[2] / d[2], [0.0, 0.0, 1.0]));
        let peg = cylinder_hit(self.tip, PEG_RADIUS, PEG_LENGTH, o, d);
        let mut best = closer(tagged(table, Surface::Table), self.block_hit(o, d));
        best = closer(best, tagged(peg, Surface::Peg));
        best = closer(best, tagged(self.gripper.hit(o, d), Surface::Gripper));
        for (i, (p, _)) in self.props.iter().enumerate() {
            best = closer(best, tagged(p.hit(o, d), Surface::Prop(i)));
        }
        best
    }

    /// The block as a box less its blind hole: a ray entering the top face
    /// within the hole's radius goes on to the hole's wall or floor.
    fn block_hit(&self, o: [f64; 3], d: [f64; 3]) -> Option<Hit> {
        if misses(self.block.c, self.block.reach, o, d) {
            return None;
        }
        let (ol, dl) = self.block.local_ray(o, d);
        let s = self.block.slabs(ol, dl).filter(|s| s.enter > EPS)?;
        let (x, y) = (ol[0] + s.enter * dl[0], ol[1] + s.enter * dl[1]);
        if s.axis == 2 && s.sign > 0.0 && x * x + y * y < HOLE_RADIUS * HOLE_RADIUS {
            return Some(hole_hit(ol, dl, self.block.half[2]));
        }
        let mut n = [0.0; 3];
        n[s.axis] = s.sign;
        Some(Hit {
            t: s.enter,
            n: self.block.to_world(n),
            surface: Surface::Block,
        })
    }

    /// Whether anything but the table lies between `p` and the light.
    fn shadowed(&self, p: [f64; 3]) -> bool {
        self.block.blocks(p, LIGHT)
            || cylinder_hit(self.tip, PEG_RADIUS, PEG_LENGTH, p, LIGHT).is_some()
            || self.gripper.blocks(p, LIGHT)
            || self.props.iter().any(|(q, _)| q.blocks(p, LIGHT))
    }

    /// The share of direct light on a surface point: n·L unless it faces
    /// away or lies in shadow.
    fn direct(&self, p: [f64; 3], n: [f64; 3]) -> f64 {
        let c = dot(n, LIGHT);
        if c <= 0.0 || self.shadowed(add(p, scale(n, SHADOW_OFFSET))) {
            0.0
        } else {
            c
        }
    }

    fn colour(&self, o: [f64; 3], d: [f64; 3]) -> [f64; 3] {
        let Some(hit) = self.trace(o, d) else {
            return BACKGROUND;
        };
        let p = add(o, scale(d, hit.t));
        let lambert = |rgb: [f64; 3], direct: f64| scale(rgb, AMBIENT + DIFFUSE * direct);
        match hit.surface {
            Surface::Table => scale(lambert(self.table_rgb, self.direct(p, hit.n)), grain(p)),
            Surface::Block => lambert(self.block_rgb, self.direct(p, hit.n)),
            Surface::Hole(depth) => scale(
                self.block_rgb,
                HOLE_MOUTH + (HOLE_FLOOR - HOLE_MOUTH) * depth,
            ),
            Surface::Peg => {
                let direct = self.direct(p, hit.n);
                let glint = if direct > 0.0 {
                    highlight(hit.n, d)
                } else {
                    0.0
                };
                add(lambert(PEG_RGB, direct), [glint; 3])
            }
            Surface::Gripper => lambert(GRIPPER_RGB, self.direct(p, hit.n)),
            Surface::Prop(i) => lambert(self.props[i].1, self.direct(p, hit.n)),
        }
    }
}

/// The hit inside the hole of a ray (block frame, origin at the block's
/// centre) that entered the top face, at height `top` in that frame, within
/// the hole's radius: the wall where it leaves the bore's cylinder, or the
/// floor, whichever comes first.
fn hole_hit(o: [f64; 3], d: [f64; 3], top: f64) -> Hit {
    let floor = (top - HOLE_DEPTH - o[2]) / d[2];
    let a = d[0] * d[0] + d[1] * d[1];
    let wall = if a > 1e-18 {
        let b = o[0] * d[0] + o[1] * d[1];
        let c = o[0] * o[0] + o[1] * o[1] - HOLE_RADIUS * HOLE_RADIUS;
        (-b + (b * b - a * c).max(0.0).sqrt()) / a
    } else {
        f64::INFINITY
    };
    let t = floor.min(wall);
    let depth = ((top - (o[2] + t * d[2])) / HOLE_DEPTH).clamp(0.0, 1.0);
    Hit {
        t,
        n: [0.0, 0.0, 1.0],
        surface: Surface::Hole(depth),
    }
}

/// The peg's Blinn–Phong highlight for normal `n` seen along `d`.
fn highlight(n: [f64; 3], d: [f64; 3]) -> f64 {
    let half = normalise(sub(LIGHT, normalise(d)));
    let mut s = dot(n, half).max(0.0);
    for _ in 0..SHININESS_SQUARINGS {
        s *= s;
    }
    SPECULAR * s
}

/// A hash of a lattice point to [0, 1) (SplitMix64's finaliser), the same
/// on every machine.
fn lattice(i: i64, j: i64) -> f64 {
    let mut z = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((z ^ (z >> 31)) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Smoothly interpolated value noise in [0, 1) at (u, v) lattice units.
fn value_noise(u: f64, v: f64) -> f64 {
    let (fu, fv) = (u.floor(), v.floor());
    let (i, j) = (fu as i64, fv as i64);
    let smooth = |t: f64| t * t * (3.0 - 2.0 * t);
    let (a, b) = (smooth(u - fu), smooth(v - fv));
    let lerp = |x: f64, y: f64, t: f64| x + (y - x) * t;
    let bottom = lerp(lattice(i, j), lattice(i + 1, j), a);
    let top = lerp(lattice(i, j + 1), lattice(i + 1, j + 1), a);
    lerp(bottom, top, b)
}

/// The table's brightness factor at `p`: long streaks along x over a finer
/// mottle, like wood grain.
fn grain(p: [f64; 3]) -> f64 {
    let streak = value_noise(p[0] / 0.05, p[1] / 0.004);
    let mottle = value_noise(p[0] / 0.006, p[1] / 0.006);
    0.78 + 0.3 * streak + 0.14 * mottle
}

impl Camera {
    pub fn new(width: usize, height: usize) -> Result<Camera> {
        let ok = |n: usize| (MIN_SIDE..=MAX_SIDE).contains(&n);
        ensure!(
            ok(width) && ok(height),
            "camera image {width}x{height} is out of range: each side must be {MIN_SIDE} to {MAX_SIDE} pixels"
        );
        Ok(Camera { width, height })
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// The scene as the camera sees it: RGB, 3 bytes per pixel, row-major,
    /// top row first.
    pub fn render(&self, phys: &Physics, look: &Look) -> Vec<u8> {
        let scene = Scene::new(&phys.block, &phys.state, look);
        let [forward, right, up] = basis();
        let (w, h) = (self.width as f64, self.height as f64);
        let (tan_x, tan_y) = (
            HALF_FOV_TAN * (w / h).max(1.0),
            HALF_FOV_TAN * (h / w).max(1.0),
        );
        let mut out = Vec::with_capacity(3 * self.width * self.height);
        for row in 0..self.height {
            let sy = tan_y * (1.0 - (2 * row + 1) as f64 / h);
            for col in 0..self.width {
                let sx = tan_x * ((2 * col + 1) as f64 / w - 1.0);
                let d = add(forward, add(scale(right, sx), scale(up, sy)));
                out.extend(scene.colour(CAMERA, d).map(quantise));
            }
        }
        out
    }
}

/// The camera's unit axes: forward (to LOOK_AT), right, and up (towards +z
/// in the image).
fn basis() -> [[f64; 3]; 3] {
    let forward = normalise(sub(LOOK_AT, CAMERA));
    let right = normalise(cross(forward, [0.0, 0.0, 1.0]));
    [forward, right, cross(right, forward)]
}
