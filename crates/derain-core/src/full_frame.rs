//! The derained frame at the camera's own size, not only the contract's 256×256 square.
//!
//! The network sees a square of the frame's short side, downscaled to the contract's size. A
//! camera's 1280×720 frame is wider than that square and has more detail than 256 pixels hold, so
//! scaling the network's output back up would blur the frame and leave its sides out. Instead:
//!
//! 1. the frame is covered by squares of its short side ([`tiles`]: evenly spaced along the long
//!    side, overlapping), each prepared exactly as the contract prepares its centre square;
//! 2. for each square, a guided filter (He, Sun & Tang, "Guided image filtering", 2013) fits in
//!    every window of the prepared frame the affine map `a·input + b`, per channel, that best gives
//!    the network's output there ([`GUIDE_RADIUS`], [`GUIDE_EPS`]);
//! 3. `a` and `b` are smooth, so they are upsampled bilinearly to the square's camera size and
//!    applied to the camera's own pixels (fast guided upsampling, He & Sun 2015): detail the
//!    network left alone stays the camera's, a streak it darkened is darkened at full resolution;
//! 4. where squares overlap, their outputs are blended with weights that fall to the square's
//!    edge ([`tile_weights`]), so no seam shows.
//!
//! On the held-out real clip at its own 960×540, the shipped model's output this way is closer
//! to the clean frame than the rainy input on PSNR and SSIM in light and heavy rain
//! (`derain experiment real --full-frame`, reports/real.md).

use image::RgbImage;

use crate::error::{Error, Result};
use crate::resize::CropBox;

/// Radius of the guided filter's windows, in pixels of the contract's frame: (2r+1)² windows.
/// Chosen with the shipped model on a rainified clip of its training footage
/// (`udacity_highway_1280x720`, `rainify --seed 5 --every 8`, every third of its 54 frames at
/// 1280×720), not on the held-out clip the report measures; measured with a numpy prototype of
/// this method (OpenCV's box filter, reflecting at the edges, where this one clips the window;
/// ε 1e-5 at radius 1 and 2, 3e-5 above), 2026-12-24: radius 1, 2, 3, 4, 6 and 8 gave heavy
/// rain 20.25, 20.27, 20.28, 20.30, 20.31 and 20.29 dB (input 17.78), light rain 26.45 to 26.77
/// rising with the radius (input 21.49), a clean frame 37.7 to 39.1 dB from itself; upsampling
/// the network's correction without the guide gave 20.19 / 0.828 and 26.32 / 0.949 against
/// radius 6's 20.31 / 0.849 and 26.70 / 0.958.
pub const GUIDE_RADIUS: u32 = 6;

/// The guided filter's regulariser on the input's variance in a window (values in [0, 1]):
/// small, so the fit follows the network wherever the input has any texture.
pub const GUIDE_EPS: f32 = 3e-5;

/// The squares of the short side that cover a `width` × `height` frame, evenly spaced along
/// its long side from one end to the other (one square for a square frame).
pub fn tiles(width: u32, height: u32) -> Vec<CropBox> {
    let side = width.min(height);
    let long = width.max(height);
    if side == 0 {
        return Vec::new();
    }
    let count = long.div_ceil(side);
    (0..count)
        .map(|i| {
            let offset = if count == 1 {
                0
            } else {
                // rounded, so the last square ends exactly at the frame's far edge
                ((u64::from(i) * u64::from(long - side) + u64::from(count - 1) / 2)
                    / u64::from(count - 1)) as u32
            };
            if width >= height {
                CropBox {
                    left: offset,
                    top: 0,
                    width: side,
                    height: side,
                }
            } else {
                CropBox {
                    left: 0,
                    top: offset,
                    width: side,
                    height: side,
                }
            }
        })
        .collect()
}

/// Blending weights of a square along the long side: rising from its edges to a plateau at a
/// quarter of its side, so that in an overlap the square whose centre is nearer counts more.
pub fn tile_weights(side: u32) -> Vec<f32> {
    let plateau = (side as f32 / 4.0).max(1.0);
    (0..side)
        .map(|i| ((i + 1).min(side - i) as f32).min(plateau))
        .collect()
}

/// Means over the (2r+1)² windows of a `size` × `size` plane, each window clipped to the plane
/// (the mean of the pixels it holds), as the guided filter's reference implementation does.
fn box_mean(plane: &[f32], size: usize, radius: usize) -> Vec<f32> {
    let mut rows = vec![0.0f32; plane.len()];
    for y in 0..size {
        let row = &plane[y * size..(y + 1) * size];
        let mut prefix = vec![0.0f32; size + 1];
        for x in 0..size {
            prefix[x + 1] = prefix[x] + row[x];
        }
        for x in 0..size {
            let (lo, hi) = (x.saturating_sub(radius), (x + radius + 1).min(size));
            rows[y * size + x] = (prefix[hi] - prefix[lo]) / (hi - lo) as f32;
        }
    }
    let mut out = vec![0.0f32; plane.len()];
    let mut prefix = vec![0.0f32; size + 1];
    for x in 0..size {
        for y in 0..size {
            prefix[y + 1] = prefix[y] + rows[y * size + x];
        }
        for y in 0..size {
            let (lo, hi) = (y.saturating_sub(radius), (y + radius + 1).min(size));
            out[y * size + x] = (prefix[hi] - prefix[lo]) / (hi - lo) as f32;
        }
    }
    out
}

/// The guided filter's mean coefficients `(a, b)` of `target ≈ a·guide + b`, per channel, for two
/// square RGB frames of one size: interleaved like the frames' pixels (three values a pixel).
pub fn guided_coefficients(
    guide: &RgbImage,
    target: &RgbImage,
    radius: u32,
    eps: f32,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let size = guide.width() as usize;
    if guide.dimensions() != target.dimensions() || guide.height() as usize != size {
        return Err(Error::invalid_input(format!(
            "guided filter: the guide ({}x{}) and target ({}x{}) must be one square size",
            guide.width(),
            guide.height(),
            target.width(),
            target.height()
        )));
    }
    let radius = radius as usize;
    let pixels = size * size;
    let mut a_out = vec![0.0f32; pixels * 3];
    let mut b_out = vec![0.0f32; pixels * 3];
    for channel in 0..3 {
        let plane = |image: &RgbImage| -> Vec<f32> {
            image
                .pixels()
                .map(|p| f32::from(p.0[channel]) / 255.0)
                .collect()
        };
        let (i, q) = (plane(guide), plane(target));
        let product =
            |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(u, v)| u * v).collect::<Vec<_>>();
        let (mean_i, mean_q) = (box_mean(&i, size, radius), box_mean(&q, size, radius));
        let mean_iq = box_mean(&product(&i, &q), size, radius);
        let mean_ii = box_mean(&product(&i, &i), size, radius);
        let mut a = vec![0.0f32; pixels];
        let mut b = vec![0.0f32; pixels];
        for k in 0..pixels {
            let variance = (mean_ii[k] - mean_i[k] * mean_i[k]).max(0.0);
            let covariance = mean_iq[k] - mean_i[k] * mean_q[k];
            a[k] = covariance / (variance + eps);
            b[k] = mean_q[k] - a[k] * mean_i[k];
        }
        let (a, b) = (box_mean(&a, size, radius), box_mean(&b, size, radius));
        for k in 0..pixels {
            a_out[k * 3 + channel] = a[k];
            b_out[k * 3 + channel] = b[k];
        }
    }
    Ok((a_out, b_out))
}

/// Bilinear taps from `side` positions onto `size` (≤ `side`) with pixel centres aligned, as an
/// image resize places them: for each position, the two source positions and the second's
/// weight (the edges repeat).
fn bilinear_taps(size: usize, side: usize) -> Vec<(usize, usize, f32)> {
    let scale = size as f32 / side as f32;
    (0..side)
        .map(|i| {
            let at = ((i as f32 + 0.5) * scale - 0.5).clamp(0.0, (size - 1) as f32);
            let first = at.floor() as usize;
            (first, (first + 1).min(size - 1), at - first as f32)
        })
        .collect()
}

/// One square's fitted map, kept at the contract's size until the frame is assembled: the
/// camera-size map is never held whole (for a 36-megapixel frame it would be 0.9 GB).
struct Square {
    tile: CropBox,
    size: usize,
    a: Vec<f32>,
    b: Vec<f32>,
    weights: Vec<f32>,
    taps: Vec<(usize, usize, f32)>,
}

/// Collects the squares of one frame and assembles the derained frame from them, a row at a
/// time.
pub struct FullFrame {
    width: u32,
    height: u32,
    squares: Vec<Square>,
    /// The squares' blending weights summed, along the long side.
    totals: Vec<f32>,
}

impl FullFrame {
    pub fn new(width: u32, height: u32) -> FullFrame {
        FullFrame {
            width,
            height,
            squares: Vec::new(),
            totals: vec![0.0; width.max(height) as usize],
        }
    }

    fn along_width(&self) -> bool {
        self.width >= self.height
    }

    /// Adds one square: `tile` where it lies in the camera frame, `prepared` and `derained` the
    /// contract's frame of it and the network's output for it.
    pub fn add(&mut self, tile: CropBox, prepared: &RgbImage, derained: &RgbImage) -> Result<()> {
        let fits = tile.width == tile.height
            && tile.width >= prepared.width()
            && u64::from(tile.left) + u64::from(tile.width) <= u64::from(self.width)
            && u64::from(tile.top) + u64::from(tile.height) <= u64::from(self.height);
        if !fits {
            return Err(Error::invalid_input(format!(
                "square {tile:?} is not a square of at least {} pixels inside the {}x{} frame",
                prepared.width(),
                self.width,
                self.height
            )));
        }
        let (a, b) = guided_coefficients(prepared, derained, GUIDE_RADIUS, GUIDE_EPS)?;
        let side = tile.width as usize;
        let size = prepared.width() as usize;
        let weights = tile_weights(tile.width);
        let start = if self.along_width() {
            tile.left
        } else {
            tile.top
        } as usize;
        for (i, weight) in weights.iter().enumerate() {
            self.totals[start + i] += weight;
        }
        self.squares.push(Square {
            tile,
            size,
            a,
            b,
            weights,
            taps: bilinear_taps(size, side),
        });
        Ok(())
    }

    /// The derained frame: each square's `a` and `b` resized bilinearly to its camera size and
    /// applied to `frame`'s own pixels, the squares blended by their weights, then clamped and
    /// rounded to 8 bits as the contract's output is. `frame` is the camera frame the squares
    /// were cut from.
    pub fn finish(&self, frame: &RgbImage) -> Result<RgbImage> {
        if frame.dimensions() != (self.width, self.height) {
            return Err(Error::invalid_input(format!(
                "the frame is {}x{}, its squares were cut from {}x{}",
                frame.width(),
                frame.height(),
                self.width,
                self.height
            )));
        }
        let along_width = self.along_width();
        let width = self.width as usize;
        let camera = frame.as_raw();
        let mut out = RgbImage::new(self.width, self.height);
        let mut row = vec![0.0f32; width * 3];
        let (mut row_a, mut row_b) = (Vec::new(), Vec::new());
        for (y, out_row) in out.as_mut().chunks_exact_mut(width * 3).enumerate() {
            row.fill(0.0);
            for square in &self.squares {
                let (top, left) = (square.tile.top as usize, square.tile.left as usize);
                let side = square.tile.width as usize;
                if y < top || y >= top + side {
                    continue;
                }
                // the square's maps at this row: its two source rows, mixed
                let (y0, y1, wy) = square.taps[y - top];
                let stride = square.size * 3;
                let mix = |map: &[f32], into: &mut Vec<f32>| {
                    into.clear();
                    let (r0, r1) = (&map[y0 * stride..][..stride], &map[y1 * stride..][..stride]);
                    into.extend(r0.iter().zip(r1).map(|(u, v)| u + (v - u) * wy));
                };
                mix(&square.a, &mut row_a);
                mix(&square.b, &mut row_b);
                let pixels = &camera[(y * width + left) * 3..][..side * 3];
                for (tx, &(x0, x1, wx)) in square.taps.iter().enumerate() {
                    let weight = square.weights[if along_width { tx } else { y - top }];
                    for c in 0..3 {
                        let (i0, i1) = (x0 * 3 + c, x1 * 3 + c);
                        let a = row_a[i0] + (row_a[i1] - row_a[i0]) * wx;
                        let b = row_b[i0] + (row_b[i1] - row_b[i0]) * wx;
                        let level = f32::from(pixels[tx * 3 + c]) / 255.0;
                        row[(left + tx) * 3 + c] += weight * (a * level + b);
                    }
                }
            }
            for (x, (value, sum)) in out_row.iter_mut().zip(&row).enumerate() {
                let total = self.totals[if along_width { x / 3 } else { y }];
                let v = if total > 0.0 { sum / total } else { 0.0 };
                *value = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiles_cover_the_frame_from_edge_to_edge() {
        assert_eq!(tiles(256, 256).len(), 1);
        let wide = tiles(1280, 720);
        assert_eq!(
            wide.iter().map(|t| t.left).collect::<Vec<_>>(),
            vec![0, 560]
        );
        assert!(wide.iter().all(|t| t.width == 720 && t.height == 720));
        let tall = tiles(540, 1700);
        assert_eq!(tall.len(), 4);
        assert_eq!(tall.last().map(|t| t.top + t.height), Some(1700));
        assert!(tall.windows(2).all(|p| p[1].top <= p[0].top + p[0].height));
        assert!(tiles(0, 10).is_empty());
    }

    #[test]
    fn weights_rise_from_the_edges_to_a_plateau() {
        let w = tile_weights(16);
        assert_eq!(w[0], 1.0);
        assert_eq!(w[15], 1.0);
        assert_eq!(w[8], 4.0);
        assert!(tile_weights(1).iter().all(|&v| v > 0.0));
    }

    #[test]
    fn box_means_of_a_constant_are_the_constant_up_to_the_edges() {
        let plane = vec![0.5f32; 64];
        assert!(box_mean(&plane, 8, 3)
            .iter()
            .all(|v| (v - 0.5).abs() < 1e-6));
        // a single bright pixel spreads over its window only
        let mut spike = vec![0.0f32; 64];
        spike[0] = 1.0;
        let mean = box_mean(&spike, 8, 1);
        assert!((mean[0] - 0.25).abs() < 1e-6); // the corner window holds 2x2 pixels
        assert_eq!(mean[3 * 8 + 3], 0.0);
    }

    fn textured(size: u32, seed: u32) -> RgbImage {
        RgbImage::from_fn(size, size, |x, y| {
            let v = (x * 7 + y * 13 + seed * 31) % 200;
            image::Rgb([v as u8 + 20, (v / 2) as u8 + 40, (255 - v) as u8])
        })
    }

    #[test]
    fn an_unchanged_output_gives_the_identity_map_where_there_is_texture() {
        let frame = textured(32, 1);
        let (a, b) = guided_coefficients(&frame, &frame, 2, 1e-6).unwrap();
        assert!(a.iter().all(|&v| (v - 1.0).abs() < 0.01));
        assert!(b.iter().all(|&v| v.abs() < 0.01));
        assert!(guided_coefficients(&frame, &textured(16, 1), 2, 1e-6).is_err());
    }

    #[test]
    fn an_untouched_square_frame_comes_back_as_it_was() {
        let frame = textured(64, 3);
        let mut full = FullFrame::new(64, 64);
        full.add(tiles(64, 64)[0], &frame, &frame).unwrap();
        let out = full.finish(&frame).unwrap();
        let worst = out
            .as_raw()
            .iter()
            .zip(frame.as_raw())
            .map(|(a, b)| a.abs_diff(*b))
            .max();
        assert!(worst <= Some(2), "largest difference {worst:?}");
    }

    #[test]
    fn taps_of_one_size_are_the_positions_and_upsampled_taps_stay_inside() {
        assert!(bilinear_taps(8, 8)
            .iter()
            .enumerate()
            .all(|(i, &(a, b, w))| a == i && w == 0.0 && b == (i + 1).min(7)));
        let taps = bilinear_taps(4, 10);
        assert_eq!(taps[0], (0, 1, 0.0)); // the edge repeats
        assert_eq!(taps[9].0, 3);
        assert!(taps
            .iter()
            .all(|&(a, b, w)| a <= b && b < 4 && (0.0..1.0).contains(&w)));
    }

    #[test]
    fn squares_outside_the_frame_and_another_frame_are_refused() {
        let frame = textured(64, 2);
        let mut full = FullFrame::new(64, 64);
        let outside = CropBox {
            left: 10,
            top: 0,
            width: 64,
            height: 64,
        };
        assert!(full.add(outside, &frame, &frame).is_err());
        full.add(tiles(64, 64)[0], &frame, &frame).unwrap();
        assert!(full.finish(&textured(32, 2)).is_err());
    }

    #[test]
    fn a_uniform_correction_applies_to_the_camera_pixels_of_every_square() {
        // the "network" darkens every pixel of its frame by 20 levels: the camera frame, larger
        // than the network's and wider (or taller) than a square, comes back 20 levels darker
        for (width, height) in [(96, 64), (64, 150)] {
            let camera = RgbImage::from_fn(width, height, |x, y| {
                image::Rgb([(x + 40) as u8, (y + 30) as u8, ((x + y) % 90 + 60) as u8])
            });
            let mut full = FullFrame::new(width, height);
            for tile in tiles(width, height) {
                let prepared = crate::resize::resize(
                    &camera,
                    tile,
                    32,
                    32,
                    crate::contract::ResizeFilter::Triangle,
                )
                .unwrap();
                let mut derained = prepared.clone();
                derained
                    .pixels_mut()
                    .for_each(|p| p.0.iter_mut().for_each(|v| *v -= 20));
                full.add(tile, &prepared, &derained).unwrap();
            }
            let out = full.finish(&camera).unwrap();
            assert_eq!(out.dimensions(), (width, height));
            let errors: Vec<i32> = out
                .as_raw()
                .iter()
                .zip(camera.as_raw())
                .map(|(o, c)| (i32::from(*c) - 20 - i32::from(*o)).abs())
                .collect();
            let mean = errors.iter().sum::<i32>() as f64 / errors.len() as f64;
            assert!(mean < 1.0, "{width}x{height}: mean error {mean}");
        }
    }
}
