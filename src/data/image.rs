//! Camera images as features: a raw `sensor_msgs/msg/Image` in one of the
//! encodings below or a `sensor_msgs/msg/CompressedImage` (JPEG, PNG) is
//! decoded, cropped and resized to the modality's size, and laid out
//! channel-major (C, H, W, as PyTorch and LeRobot hold an image).
//!
//! | encoding | channels | feature value |
//! | --- | --- | --- |
//! | `rgb8`, `bgr8`, `rgba8`, `bgra8` | 3 (alpha dropped, BGR reordered) | byte / 255 |
//! | `mono8` | 1 | byte / 255 |
//! | `mono16` | 1 | value / 65535 |
//! | `16UC1` | 1, depth | millimetres / 1000 (metres) |
//! | `32FC1` | 1, depth | metres; NaN and ±∞ (no return) → 0, as `16UC1` writes it |
//! | JPEG, 8-bit PNG | 1 or 3 | byte / 255 |
//! | 16-bit PNG | 1 or 3 | value / 65535 |
//!
//! A colour image in a one-channel modality is converted to luma (ITU-R
//! BT.601 weights, as OpenCV and PIL do); a one-channel image in a
//! three-channel modality is repeated over the channels; a depth image
//! only goes into a one-channel modality. Resizing is PIL's antialiased
//! bilinear filter (a triangle whose support widens with the reduction), so
//! a frame reduced to 64 × 64 averages every pixel it covers instead of
//! sampling a few and aliasing.

use super::msgs::{CompressedImage, Image};
use crate::config::ImageShape;
use crate::error::Result;
use crate::{bail, ensure};

/// The most pixels forcing decodes from one message (a 16-megapixel frame):
/// a corrupt header cannot ask for more memory than that.
pub const MAX_PIXELS: usize = 4096 * 4096;
/// The largest side a modality resizes to.
pub const MAX_SIDE: usize = 1024;
/// Deflate expands a byte into at most 1032 (RFC 1951's longest match per
/// code), so a PNG declaring more raw bytes than that many times its file
/// is corrupt.
#[cfg(feature = "camera")]
const PNG_EXPANSION: usize = 1032;
/// JPEG has no such hard bound (progressive end-of-band runs code many
/// blocks in a few bits), but frames stay far below 1024 pixels per byte
/// (Pillow writes a uniformly black 1080p frame, baseline or progressive,
/// in 8 KB: 250 per byte), so a header that declares more is refused
/// before its pixels are allocated.
#[cfg(feature = "camera")]
const JPEG_PIXELS_PER_BYTE: usize = 1024;

/// A region of the source image, in its pixels: `[x, y, width, height]` in
/// the TOML, taken before resizing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Crop {
    pub x: usize,
    pub y: usize,
    pub width: usize,
    pub height: usize,
}

/// What an image modality keeps of each frame. `channels` is learned from
/// the first frame when the config does not give it (3 for colour, 1 for
/// mono and depth), so every step of every episode has the same layout.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageSpec {
    pub width: usize,
    pub height: usize,
    pub channels: Option<usize>,
    pub crop: Option<Crop>,
    /// Whether the frames are depth, from the first frame.
    pub depth: Option<bool>,
}

impl ImageSpec {
    /// Checks the options a TOML gave.
    pub fn new(
        width: Option<usize>,
        height: Option<usize>,
        channels: Option<usize>,
        crop: Option<Vec<usize>>,
    ) -> Result<ImageSpec> {
        let (Some(width), Some(height)) = (width, height) else {
            bail!("an image modality needs 'width' and 'height' (the size frames are resized to)");
        };
        ensure!(
            (1..=MAX_SIDE).contains(&width) && (1..=MAX_SIDE).contains(&height),
            "'width' and 'height' must be 1 to {MAX_SIDE}, got {width} × {height}"
        );
        if let Some(c) = channels {
            ensure!(c == 1 || c == 3, "'channels' must be 1 or 3, got {c}");
        }
        let crop = match crop.as_deref() {
            None => None,
            Some(&[x, y, w, h]) => {
                ensure!(
                    w > 0 && h > 0,
                    "'crop' must have a positive width and height"
                );
                Some(Crop {
                    x,
                    y,
                    width: w,
                    height: h,
                })
            }
            Some(v) => bail!(
                "'crop' is [x, y, width, height] in source pixels, got {} values",
                v.len()
            ),
        };
        Ok(ImageSpec {
            width,
            height,
            channels,
            crop,
            depth: None,
        })
    }

    /// The frame layout, once the first frame is seen.
    pub fn shape(&self) -> Option<ImageShape> {
        Some(ImageShape {
            width: self.width,
            height: self.height,
            channels: self.channels?,
            depth: self.depth?,
        })
    }

    /// The feature size once the channels are known.
    pub fn dim(&self) -> Option<usize> {
        self.channels.map(|c| c * self.width * self.height)
    }

    /// Appends one frame's features, C × H × W, to `out`.
    pub fn extract(&mut self, pic: &Picture, out: &mut Vec<f32>) -> Result<()> {
        let c = *self.channels.get_or_insert(pic.channels);
        let depth = *self.depth.get_or_insert(pic.depth);
        ensure!(
            depth == pic.depth,
            "a {} frame on a topic whose first frame was {}",
            if pic.depth { "depth" } else { "colour or mono" },
            if depth { "depth" } else { "colour or mono" }
        );
        ensure!(
            !(pic.depth && c == 3),
            "a depth image has one channel; this modality has 3 ('channels = 1' keeps depth)"
        );
        let crop = self.crop.unwrap_or(Crop {
            x: 0,
            y: 0,
            width: pic.width,
            height: pic.height,
        });
        ensure!(
            crop.x
                .checked_add(crop.width)
                .is_some_and(|r| r <= pic.width)
                && crop
                    .y
                    .checked_add(crop.height)
                    .is_some_and(|b| b <= pic.height),
            "crop [{}, {}, {}, {}] lies outside the {} × {} image",
            crop.x,
            crop.y,
            crop.width,
            crop.height,
            pic.width,
            pic.height
        );
        let xs = Filter::new(crop.width, self.width);
        let ys = Filter::new(crop.height, self.height);
        let plane = self.width * self.height;
        let start = out.len();
        out.resize(start + c * plane, 0.0);
        // One source channel at a time: converted, filtered along x over the
        // crop's rows, then along y.
        let mut rows = vec![0f32; crop.height * self.width];
        let mut src = vec![0f32; crop.width];
        for ch in 0..c {
            for (r, row) in rows.chunks_exact_mut(self.width).enumerate() {
                let y = crop.y + r;
                for (i, v) in src.iter_mut().enumerate() {
                    *v = pic.channel_value(y, crop.x + i, ch, c);
                }
                xs.apply(&src, 1, row, 1);
            }
            let dst = &mut out[start + ch * plane..start + (ch + 1) * plane];
            for x in 0..self.width {
                ys.apply(&rows[x..], self.width, &mut dst[x..], self.width);
            }
        }
        Ok(())
    }
}

/// A decoded frame: `height × width × channels` values, row-major, already
/// in feature units (see the table above).
#[derive(Clone, Debug, PartialEq)]
pub struct Picture {
    pub width: usize,
    pub height: usize,
    /// 1 or 3.
    pub channels: usize,
    /// Depth in metres rather than intensity.
    pub depth: bool,
    pub values: Vec<f32>,
}

impl Picture {
    /// The value of channel `ch` of a `c`-channel view of pixel (y, x).
    fn channel_value(&self, y: usize, x: usize, ch: usize, c: usize) -> f32 {
        let at = (y * self.width + x) * self.channels;
        match (self.channels, c) {
            (1, _) => self.values[at],
            (3, 3) => self.values[at + ch],
            _ => {
                let p = &self.values[at..at + 3];
                0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]
            }
        }
    }

    /// Decodes a raw image, refusing sizes its data does not hold before
    /// anything is allocated for them.
    pub fn from_image(m: &Image) -> Result<Picture> {
        let enc = m.encoding.as_str();
        // The encoding is matched once per frame, not once per pixel.
        let layout = match enc {
            "rgb8" => Layout::Rgb { bytes: 3, bgr: false },
            "bgr8" => Layout::Rgb { bytes: 3, bgr: true },
            "rgba8" => Layout::Rgb { bytes: 4, bgr: false },
            "bgra8" => Layout::Rgb { bytes: 4, bgr: true },
            "mono8" | "8UC1" => Layout::Mono8,
            "mono16" => Layout::Mono16 { scale: 65535.0 },
            "16UC1" => Layout::Mono16 { scale: 1000.0 },
            "32FC1" => Layout::Float,
            _ => bail!(
                "Image encoding '{enc}' is not one forcing reads (rgb8, bgr8, rgba8, bgra8, mono8, mono16, 16UC1, 32FC1)"
            ),
        };
        let (bytes, channels) = match layout {
            Layout::Rgb { bytes, .. } => (bytes, 3),
            Layout::Mono8 => (1, 1),
            Layout::Mono16 { .. } => (2, 1),
            Layout::Float => (4, 1),
        };
        let depth = matches!(enc, "16UC1" | "32FC1");
        let (w, h, step) = (m.width as usize, m.height as usize, m.step as usize);
        check_size(w, h)?;
        ensure!(
            step >= w * bytes,
            "Image step {step} is shorter than a row of {w} {enc} pixels ({} bytes)",
            w * bytes
        );
        match step
            .checked_mul(h - 1)
            .and_then(|n| n.checked_add(w * bytes))
        {
            Some(n) if n <= m.data.len() => {}
            _ => bail!(
                "Image of {h} rows of {step} bytes lies outside its {} data bytes",
                m.data.len()
            ),
        }
        let big = m.is_bigendian != 0;
        let mut values = Vec::with_capacity(w * h * channels);
        for row in m.data.chunks(step).take(h) {
            let px = row[..w * bytes].chunks_exact(bytes);
            match layout {
                Layout::Rgb { bgr: false, .. } => {
                    px.for_each(|p| values.extend(p[..3].iter().map(|&b| b as f32 / 255.0)))
                }
                Layout::Rgb { bgr: true, .. } => {
                    px.for_each(|p| values.extend(p[..3].iter().rev().map(|&b| b as f32 / 255.0)))
                }
                Layout::Mono8 => values.extend(px.map(|p| p[0] as f32 / 255.0)),
                Layout::Mono16 { scale } => values.extend(px.map(|p| {
                    let b = [p[0], p[1]];
                    let v = if big {
                        u16::from_be_bytes(b)
                    } else {
                        u16::from_le_bytes(b)
                    };
                    v as f32 / scale
                })),
                Layout::Float => values.extend(px.map(|p| {
                    let b = [p[0], p[1], p[2], p[3]];
                    let v = if big {
                        f32::from_be_bytes(b)
                    } else {
                        f32::from_le_bytes(b)
                    };
                    if v.is_finite() {
                        v
                    } else {
                        0.0
                    }
                })),
            }
        }
        Ok(Picture {
            width: w,
            height: h,
            channels,
            depth,
            values,
        })
    }

    /// Decodes a compressed image by its contents (JPEG or PNG signature):
    /// `format` strings vary between drivers (`jpeg`, `rgb8; jpeg compressed
    /// bgr8`, …), the file's first bytes do not.
    pub fn from_compressed(m: &CompressedImage) -> Result<Picture> {
        ensure!(
            !m.format.contains("compressedDepth"),
            "CompressedImage format '{}' is compressed_depth_image_transport's, which forcing does not read (record the raw 16UC1 or 32FC1 depth)",
            m.format
        );
        let d = &m.data;
        if d.starts_with(&[0xFF, 0xD8, 0xFF]) {
            decode_jpeg(d)
        } else if d.starts_with(b"\x89PNG\r\n\x1a\n") {
            decode_png(d)
        } else {
            bail!(
                "CompressedImage (format '{}') holds neither a JPEG nor a PNG file",
                m.format
            )
        }
    }
}

/// A raw encoding's pixel layout.
#[derive(Clone, Copy)]
enum Layout {
    /// 8-bit colour, 3 or 4 bytes a pixel, red first or blue first.
    Rgb {
        bytes: usize,
        bgr: bool,
    },
    Mono8,
    /// 16-bit, divided by `scale` (65535 for intensity, 1000 for mm depth).
    Mono16 {
        scale: f32,
    },
    /// 32-bit float depth in metres.
    Float,
}

fn check_size(w: usize, h: usize) -> Result<()> {
    ensure!(w > 0 && h > 0, "image is {w} × {h} pixels");
    ensure!(
        w.checked_mul(h).is_some_and(|n| n <= MAX_PIXELS),
        "image of {w} × {h} pixels is larger than the {MAX_PIXELS} pixels forcing decodes"
    );
    Ok(())
}

#[cfg(feature = "camera")]
fn decode_jpeg(data: &[u8]) -> Result<Picture> {
    use zune_jpeg::zune_core::bytestream::ZCursor;
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;
    let side = (MAX_PIXELS as f64).sqrt() as usize;
    let opts = DecoderOptions::default()
        .set_max_width(side)
        .set_max_height(side)
        .jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut dec = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(data), opts);
    let bad = |e: zune_jpeg::errors::DecodeErrors| {
        crate::error::Error::Msg(format!("JPEG: {}", e.to_string().replace('\n', " ")))
    };
    dec.decode_headers().map_err(bad)?;
    let info = dec.info().expect("headers decoded");
    let (w, h) = (info.width as usize, info.height as usize);
    check_size(w, h)?;
    ensure!(
        w * h <= JPEG_PIXELS_PER_BYTE * data.len(),
        "JPEG of {} bytes declares {w} × {h} pixels, more than {JPEG_PIXELS_PER_BYTE} per byte: its header is corrupt",
        data.len()
    );
    let px = dec.decode().map_err(bad)?;
    ensure!(
        px.len() == w * h * 3,
        "JPEG of {w} × {h} pixels decoded to {} bytes",
        px.len()
    );
    Ok(Picture {
        width: w,
        height: h,
        channels: 3,
        depth: false,
        values: px.iter().map(|&b| b as f32 / 255.0).collect(),
    })
}

#[cfg(feature = "camera")]
fn decode_png(data: &[u8]) -> Result<Picture> {
    use png::{BitDepth, ColorType, Transformations};
    let bad = |e: png::DecodingError| crate::error::Error::Msg(format!("PNG: {e}"));
    let mut dec = png::Decoder::new_with_limits(
        std::io::Cursor::new(data),
        // The decoder's own allocations (rows, palette, text chunks) stay
        // within what a largest frame needs.
        png::Limits {
            bytes: MAX_PIXELS * 8,
        },
    );
    // Palettes and low bit depths expand to 8 bits; 16 bits stay.
    dec.set_transformations(Transformations::EXPAND);
    let mut reader = dec.read_info().map_err(bad)?;
    let (w, h) = {
        let info = reader.info();
        (info.width as usize, info.height as usize)
    };
    check_size(w, h)?;
    let raw = reader.info().raw_bytes();
    ensure!(
        raw <= PNG_EXPANSION * data.len(),
        "PNG of {} bytes declares {w} × {h} pixels ({raw} bytes), more than deflate can expand it to",
        data.len()
    );
    let (color, bits) = reader.output_color_type();
    let Some(size) = reader.output_buffer_size() else {
        bail!("PNG of {w} × {h} pixels is too large");
    };
    let mut buf = vec![0u8; size];
    let frame = reader.next_frame(&mut buf).map_err(bad)?;
    let bytes = &buf[..frame.buffer_size()];
    let samples = color.samples();
    let wide = bits == BitDepth::Sixteen;
    let sample = |i: usize| -> f32 {
        if wide {
            u16::from_be_bytes([bytes[2 * i], bytes[2 * i + 1]]) as f32 / 65535.0
        } else {
            bytes[i] as f32 / 255.0
        }
    };
    let channels = match color {
        ColorType::Grayscale | ColorType::GrayscaleAlpha => 1,
        _ => 3,
    };
    let per = if wide { 2 } else { 1 };
    ensure!(
        bytes.len() == w * h * samples * per,
        "PNG of {w} × {h} pixels decoded to {} bytes",
        bytes.len()
    );
    let mut values = Vec::with_capacity(w * h * channels);
    for p in 0..w * h {
        values.extend((0..channels).map(|c| sample(p * samples + c)));
    }
    Ok(Picture {
        width: w,
        height: h,
        channels,
        depth: false,
        values,
    })
}

#[cfg(not(feature = "camera"))]
fn decode_jpeg(_: &[u8]) -> Result<Picture> {
    bail!("this build of forcing reads no JPEG (it was built without the `camera` feature)")
}

#[cfg(not(feature = "camera"))]
fn decode_png(_: &[u8]) -> Result<Picture> {
    bail!("this build of forcing reads no PNG (it was built without the `camera` feature)")
}

/// PIL's antialiased bilinear resampling along one axis: output pixel `i`
/// of `n` covers source pixels around centre `(i + ½)·s` (s = source /
/// output length), weighted by a triangle of half-width max(s, 1),
/// normalised.
struct Filter {
    /// Per output pixel: its first source pixel (in the crop) and weights.
    taps: Vec<(usize, Vec<f32>)>,
}

impl Filter {
    fn new(src: usize, dst: usize) -> Filter {
        let scale = src as f64 / dst as f64;
        let support = scale.max(1.0);
        let taps = (0..dst)
            .map(|i| {
                let centre = (i as f64 + 0.5) * scale;
                let lo = ((centre - support).floor().max(0.0)) as usize;
                let hi = ((centre + support).ceil() as usize).min(src);
                let mut w: Vec<f64> = (lo..hi)
                    .map(|j| (1.0 - ((j as f64 + 0.5 - centre) / support).abs()).max(0.0))
                    .collect();
                let total: f64 = w.iter().sum();
                w.iter_mut().for_each(|v| *v /= total);
                (lo, w.into_iter().map(|v| v as f32).collect())
            })
            .collect();
        Filter { taps }
    }

    /// `dst[i · dst_stride] = Σ_j w_ij · src[(lo_i + j) · src_stride]`.
    fn apply(&self, src: &[f32], src_stride: usize, dst: &mut [f32], dst_stride: usize) {
        for (i, (lo, w)) in self.taps.iter().enumerate() {
            dst[i * dst_stride] = w
                .iter()
                .enumerate()
                .map(|(j, &wj)| wj * src[(lo + j) * src_stride])
                .sum();
        }
    }
}
