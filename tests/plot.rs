//! The PNG pictures: they decode, have the documented size, are drawn (not
//! blank), carry text where titles and labels go, and put the right colour
//! in every heatmap cell; bad input is refused in one line with nothing
//! written.

mod common;

use common::fresh_seed;
use forcing::plot::{self, FrameGrid, Heatmap, Panel, Series};
use forcing::rng::Rng;
use std::path::Path;

fn tmp(tag: &str) -> common::Scratch {
    common::Scratch::new(&format!("plot-{tag}"))
}

/// An RGB picture as decoded by the `png` crate.
struct Picture {
    w: u32,
    h: u32,
    px: Vec<[u8; 3]>,
}

impl Picture {
    fn read(path: &Path) -> Picture {
        let file = std::fs::File::open(path).unwrap();
        let mut reader = png::Decoder::new(std::io::BufReader::new(file))
            .read_info()
            .unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(info.bit_depth, png::BitDepth::Eight);
        let px = buf[..info.buffer_size()]
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        Picture {
            w: info.width,
            h: info.height,
            px,
        }
    }

    fn at(&self, x: u32, y: u32) -> [u8; 3] {
        self.px[(y * self.w + x) as usize]
    }

    /// Pixels in `[x0, x1) × [y0, y1)` darker than mid grey: drawn text or lines.
    fn dark_in(&self, (x0, x1): (u32, u32), (y0, y1): (u32, u32)) -> usize {
        let mut n = 0;
        for y in y0..y1.min(self.h) {
            for x in x0..x1.min(self.w) {
                if luminance(self.at(x, y)) < 100.0 {
                    n += 1;
                }
            }
        }
        n
    }

    fn count(&self, c: [u8; 3]) -> usize {
        self.px.iter().filter(|p| **p == c).count()
    }
}

fn luminance([r, g, b]: [u8; 3]) -> f64 {
    0.2126 * r as f64 + 0.7152 * g as f64 + 0.0722 * b as f64
}

#[test]
fn the_colour_scale_runs_white_to_dark_red_and_darkens_monotonically() {
    assert_eq!(plot::colour(0.0), [255, 255, 255]);
    assert_eq!(plot::colour(1.0), [128, 0, 38]);
    assert_eq!(plot::colour(-3.0), plot::colour(0.0));
    assert_eq!(plot::colour(7.0), plot::colour(1.0));
    let mut last = f64::INFINITY;
    for i in 0..=200 {
        let l = luminance(plot::colour(i as f32 / 200.0));
        assert!(
            l <= last + 1e-9,
            "luminance rises at t = {}",
            i as f32 / 200.0
        );
        last = l;
    }
}

#[test]
fn heatmap_cells_titles_labels_and_colour_bar() {
    let mut rng = Rng::new(fresh_seed("heatmap"));
    let names: Vec<String> = ["proprio", "wrench", "pc_partial", "pc_full", "action"]
        [..1 + rng.below(5) as usize]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let (rows, cols) = (names.len(), 2 + rng.below(15) as usize);
    let values: Vec<f32> = (0..rows * cols)
        .map(|_| (rng.uniform() * 3.0) as f32)
        .collect();
    let mark = (
        rng.below(rows as u64) as usize,
        rng.below(cols as u64) as usize,
    );
    let first_step = rng.below(100) as usize;
    let hm = Heatmap {
        title: "Sweep anomaly scores",
        values: &values,
        rows: &names,
        first_step,
        col_label: "step",
        value_label: "sweep score",
        mark: Some(mark),
    };
    let d = tmp("heatmap");
    let path = d.join("anomaly_heatmap.png");
    hm.write(&path).unwrap();
    let pic = Picture::read(&path);
    assert_eq!((pic.w, pic.h), hm.size());
    // Wide enough for its labels: the old picture was 240 × 144 for 10 × 5.
    assert!(pic.w >= 200 + 48 * cols as u32 && pic.h >= 100 + 34 * rows as u32);

    // Every cell holds its value's colour on the scale 0..max (sampled in a
    // corner, clear of the printed value), and darker means larger.
    let hi = values.iter().cloned().fold(0.0f32, f32::max);
    let mut seen = Vec::new();
    for r in 0..rows {
        for c in 0..cols {
            let (x0, y0, _, _) = hm.cell(r, c);
            let got = pic.at(x0 + 3, y0 + 3);
            let v = values[r * cols + c];
            assert_eq!(got, plot::colour(v / hi), "cell ({r}, {c}) = {v}");
            seen.push((v, luminance(got)));
        }
    }
    seen.sort_by(|a, b| a.0.total_cmp(&b.0));
    assert!(seen.windows(2).all(|w| w[1].1 <= w[0].1 + 1e-9));

    // The marked cell's frame is black; every other cell keeps a white gap.
    for r in 0..rows {
        for c in 0..cols {
            let (x0, y0, _, y1) = hm.cell(r, c);
            let edge = pic.at(x0, (y0 + y1) / 2);
            if (r, c) == mark {
                assert_eq!(edge, [0, 0, 0], "marked cell ({r}, {c}) has no frame");
            } else if (r, c + 1) != mark && (r, c.wrapping_sub(1)) != mark {
                assert_eq!(edge, [255, 255, 255], "cell ({r}, {c}) is framed");
            }
        }
    }

    // Text where the title, each row's name and each column's step go.
    let (gx0, gy0, _, _) = hm.cell(0, 0);
    let (_, _, gx1, gy1) = hm.cell(rows - 1, cols - 1);
    assert!(pic.dark_in((0, pic.w), (0, gy0 - 4)) > 50, "no title");
    for (r, name) in names.iter().enumerate() {
        let (_, y0, _, y1) = hm.cell(r, 0);
        assert!(
            pic.dark_in((30, gx0 - 2), (y0, y1)) > 10,
            "row '{name}' has no name"
        );
    }
    for c in 0..cols {
        let (x0, _, x1, _) = hm.cell(0, c);
        assert!(
            pic.dark_in((x0, x1), (gy1 + 6, gy1 + 24)) > 5,
            "column {c} has no step"
        );
    }
    assert!(pic.dark_in((0, 30), (gy0, gy1)) > 20, "no row axis title");
    assert!(
        pic.dark_in((gx0, gx1), (gy1 + 26, pic.h)) > 20,
        "no column axis title"
    );
    // The colour bar, right of the grid: the scale's ends and ticks with numbers.
    // The bar lightens from the scale's top colour down, in many steps.
    let top = plot::colour(1.0);
    let x = (gx1..pic.w)
        .find(|&x| pic.at(x, gy0) == top)
        .expect("no colour bar right of the grid");
    let column: Vec<[u8; 3]> = (gy0..gy1).map(|y| pic.at(x, y)).collect();
    assert!(
        column
            .windows(2)
            .all(|w| luminance(w[1]) + 1e-9 >= luminance(w[0])),
        "the colour bar does not lighten from top to bottom"
    );
    let mut distinct = column.clone();
    distinct.sort();
    distinct.dedup();
    assert!(
        distinct.len() > column.len() / 2,
        "{} colours",
        distinct.len()
    );
    assert!(
        pic.dark_in((gx1 + 45, pic.w), (gy0, gy1)) > 40,
        "no colour bar numbers"
    );
}

#[test]
fn heatmap_refuses_bad_shapes_and_marks_in_one_line() {
    let d = tmp("heatmap-bad");
    let names = vec!["a".to_string(), "b".to_string()];
    let values = vec![0.5f32; 7];
    let path = d.join("h.png");
    let bad = |values: &[f32], mark| {
        let e = Heatmap {
            title: "t",
            values,
            rows: &names,
            first_step: 0,
            col_label: "step",
            value_label: "score",
            mark,
        }
        .write(&path)
        .unwrap_err()
        .to_string();
        assert!(!e.contains('\n') && e.contains("h.png"), "{e}");
        assert!(!path.exists());
        e
    };
    assert!(bad(&values, None).contains("7 values"));
    assert!(bad(&[], None).contains("0 values"));
    assert!(bad(&values[..6], Some((2, 0))).contains("outside 2 × 3"));
    assert!(bad(&vec![0.0; 2 * 201], None).contains("too large"));
    // Non-finite scores draw (as the scale's low end) instead of failing.
    let mut v = vec![1.0f32; 6];
    v[1] = f32::NAN;
    v[4] = f32::INFINITY;
    Heatmap {
        title: "t",
        values: &v,
        rows: &names,
        first_step: 0,
        col_label: "step",
        value_label: "score",
        mark: None,
    }
    .write(&path)
    .unwrap();
    assert!(Picture::read(&path).w > 0);
}

#[test]
fn loss_curve_has_its_size_a_line_and_labels() {
    let mut rng = Rng::new(fresh_seed("loss"));
    let n = 20 + rng.below(3000) as usize;
    let start = rng.below(500);
    let points: Vec<(u64, f32)> = (0..n)
        .map(|i| {
            let l = (2.0 * (-(i as f64) / n as f64 * 4.0).exp() * (1.0 + 0.3 * rng.normal().abs()))
                as f32;
            (start + i as u64 + 1, l)
        })
        .collect();
    let d = tmp("loss");
    let path = d.join("one.loss.png");
    plot::loss_curve("Training loss of one", &points, &path).unwrap();
    let pic = Picture::read(&path);
    assert_eq!((pic.w, pic.h), plot::LOSS_SIZE);
    // The running mean's colour draws a curve across most of the width.
    let mean = [8, 81, 156];
    assert!(pic.count(mean) > pic.w as usize / 2, "no mean curve");
    let cols_with_curve = (0..pic.w)
        .filter(|&x| (0..pic.h).any(|y| pic.at(x, y) == mean))
        .count();
    assert!(
        cols_with_curve > pic.w as usize * 6 / 10,
        "{cols_with_curve}"
    );
    // Title at the top, step numbers along the bottom, loss numbers on the left.
    assert!(pic.dark_in((0, pic.w), (0, 40)) > 50, "no title");
    assert!(
        pic.dark_in((100, pic.w), (pic.h - 60, pic.h)) > 100,
        "no step axis"
    );
    assert!(pic.dark_in((0, 90), (50, pic.h - 60)) > 100, "no loss axis");

    // No finite positive loss: still a picture with its axes.
    let path2 = d.join("nan.loss.png");
    plot::loss_curve("t", &[(1, f32::NAN), (2, -1.0)], &path2).unwrap();
    let pic = Picture::read(&path2);
    assert_eq!((pic.w, pic.h), plot::LOSS_SIZE);
    assert!(pic.dark_in((0, pic.w), (0, pic.h)) > 500);
}

#[test]
fn time_panels_draw_every_series_and_refuse_bad_ranges() {
    let mut rng = Rng::new(fresh_seed("panels"));
    let n = 10 + rng.below(400) as usize;
    let walk = |rng: &mut Rng| -> Vec<f64> {
        let mut v = 0.0;
        (0..n)
            .map(|_| {
                v += rng.normal();
                v
            })
            .collect()
    };
    let colours = [[30, 80, 200], [200, 40, 40], [40, 160, 60]];
    let mut panels: Vec<Panel> = colours
        .iter()
        .enumerate()
        .map(|(i, &colour)| {
            let values = walk(&mut rng);
            let lo = values.iter().cloned().fold(f64::INFINITY, f64::min) - 1.0;
            let hi = values.iter().cloned().fold(f64::NEG_INFINITY, f64::max) + 1.0;
            Panel {
                label: format!("panel {i} (unit)"),
                range: (lo, hi),
                series: vec![Series {
                    name: format!("series {i}"),
                    colour,
                    values,
                }],
            }
        })
        .collect();
    // A missing sample is left out, not drawn at the panel's edge.
    panels[0].series[0].values[n / 2] = f64::NAN;
    let d = tmp("panels");
    let path = d.join("episode.png");
    plot::time_panels("An episode", 0.1, "time (s)", &panels, &path).unwrap();
    let pic = Picture::read(&path);
    assert_eq!((pic.w, pic.h), plot::panels_size(3));
    let band = pic.h / 3;
    for (i, c) in colours.iter().enumerate() {
        // Each series in its own third of the picture.
        let in_band = (0..pic.w)
            .flat_map(|x| (0..pic.h).map(move |y| (x, y)))
            .filter(|&(x, y)| pic.at(x, y) == *c)
            .map(|(_, y)| (y / band).min(2) as usize)
            .collect::<Vec<_>>();
        assert!(in_band.len() > 200, "series {i} not drawn");
        assert!(
            in_band.iter().all(|&b| b == i),
            "series {i} outside its panel"
        );
    }
    assert!(pic.dark_in((0, pic.w), (0, 35)) > 50, "no title");

    let mut bad = panels;
    bad[1].range = (1.0, 1.0);
    let path = d.join("bad.png");
    let e = plot::time_panels("t", 0.1, "time (s)", &bad, &path)
        .unwrap_err()
        .to_string();
    assert!(e.contains("panel 1 (unit)") && !e.contains('\n'), "{e}");
    let e = plot::time_panels("t", 0.0, "time (s)", &bad[..1], &path)
        .unwrap_err()
        .to_string();
    assert!(e.contains("not positive"), "{e}");
    let e = plot::time_panels("t", 0.1, "s", &[], &path)
        .unwrap_err()
        .to_string();
    assert!(e.contains("0 panels"), "{e}");
    assert!(!path.exists());
}

/// Every frame pixel is drawn as a square of its colour (values clamped to
/// 0..1, grey for one channel), with the row names left of the rows, the
/// column names under the columns and the title on top.
#[test]
fn frame_grid_draws_every_pixel_and_its_labels() {
    let mut rng = Rng::new(fresh_seed("frame grid"));
    for channels in [3, 1] {
        let (height, width) = (4 + rng.below(13) as usize, 4 + rng.below(13) as usize);
        let (rows, cols) = (1 + rng.below(3) as usize, 1 + rng.below(4) as usize);
        let dim = channels * height * width;
        // Values past both ends of 0..1 too, which the picture clamps.
        let grid_rows: Vec<(String, Vec<f32>)> = (0..rows)
            .map(|r| {
                let frames = (0..cols * dim)
                    .map(|_| (rng.uniform() * 1.4 - 0.2) as f32)
                    .collect();
                (format!("row {r}"), frames)
            })
            .collect();
        let columns: Vec<String> = (0..cols).map(|c| format!("step +{c}")).collect();
        let grid = FrameGrid {
            title: "Predicted frames",
            rows: &grid_rows,
            channels,
            height,
            width,
            columns: &columns,
        };
        let d = tmp(&format!("frames{channels}"));
        let path = d.join("frames.png");
        grid.write(&path).unwrap();
        let pic = Picture::read(&path);
        assert_eq!((pic.w, pic.h), grid.size());
        let byte = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        let plane = height * width;
        for (r, (_, frames)) in grid_rows.iter().enumerate() {
            for c in 0..cols {
                for y in 0..height {
                    for x in 0..width {
                        let at = |ch: usize| byte(frames[c * dim + ch * plane + y * width + x]);
                        let want = if channels == 3 {
                            [at(0), at(1), at(2)]
                        } else {
                            [at(0); 3]
                        };
                        let (px, py, z) = grid.pixel(r, c, y, x);
                        for (dx, dy) in [(0, 0), (z - 1, z - 1)] {
                            assert_eq!(
                                pic.at(px + dx, py + dy),
                                want,
                                "{channels} channels: row {r} column {c} pixel ({y}, {x})"
                            );
                        }
                    }
                }
            }
        }
        // Text: the title above the first row, each row's name left of it,
        // each column's name under the last row.
        let (fx, fy, _) = grid.pixel(0, 0, 0, 0);
        assert!(pic.dark_in((0, pic.w), (0, fy)) > 20, "no title");
        for r in 0..rows {
            let (_, y0, _) = grid.pixel(r, 0, 0, 0);
            let (_, y1, z) = grid.pixel(r, 0, height - 1, 0);
            assert!(
                pic.dark_in((0, fx), (y0, y1 + z)) > 10,
                "no name for row {r}"
            );
        }
        let (_, below, z) = grid.pixel(rows - 1, 0, height - 1, 0);
        for c in 0..cols {
            let (x0, _, _) = grid.pixel(0, c, 0, 0);
            let (x1, _, _) = grid.pixel(0, c, 0, width - 1);
            assert!(
                pic.dark_in((x0, x1 + z), (below + z, pic.h)) > 10,
                "no name under column {c}"
            );
        }
    }
}

/// Frames that cannot be drawn are refused in one line, nothing written.
#[test]
fn frame_grid_refuses_bad_shapes_in_one_line() {
    let d = tmp("frames-bad");
    let path = d.join("frames.png");
    let one = vec![("a".to_string(), vec![0.5f32; 2 * 4 * 4])];
    let cols = ["x".to_string()];
    let none: &[String] = &[];
    let cases = [
        (2, &one, &cols[..], "channels cannot be drawn"),
        (1, &one, none, "one column name each"),
        (3, &one, &cols[..], "whole frames"),
    ];
    for (channels, rows, columns, want) in cases {
        let grid = FrameGrid {
            title: "t",
            rows,
            channels,
            height: 4,
            width: 4,
            columns,
        };
        let err = grid.write(&path).unwrap_err().to_string();
        assert!(err.contains(want) && !err.contains('\n'), "{err}");
        assert!(!path.exists(), "{err}: a file was written");
    }
}
