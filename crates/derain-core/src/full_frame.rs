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

use std::cell::RefCell;

use image::RgbImage;

#[cfg(target_arch = "x86_64")]
use crate::direct_conv::host_has_avx2_fma;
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

/// Each value of a `size` × `size` plane of `channels` interleaved values a pixel, replaced by
/// its mean over the (2r+1)² window around it, each window clipped to the plane (the mean of
/// the pixels it holds), as the guided filter's reference implementation does. The means are
/// written to `out`; `plane` is left holding the row means.
///
/// The window is separable, and each pass is a running sum (a value enters the window, one
/// leaves) kept in f64, so no error builds up along the plane: the fit subtracts means (a
/// variance) next to a small regulariser. Along a row the sums of all `channels` advance
/// together; down the columns whole rows do, so both passes vectorise.
fn box_mean(plane: &mut [f32], window: BoxWindow, out: &mut Vec<f32>) {
    #[cfg(target_arch = "x86_64")]
    if host_has_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA.
        return unsafe { box_mean_avx2(plane, window, out) };
    }
    box_mean_loops(plane, window, out)
}

/// A [`box_mean`]'s plane and window: `size` × `size` pixels of `channels` values, windows of
/// (2·`radius` + 1)² pixels.
#[derive(Debug, Clone, Copy)]
struct BoxWindow {
    size: usize,
    channels: usize,
    radius: usize,
}

/// [`box_mean`] compiled for AVX2: four f64 sums a register, where x86-64's baseline SSE2 holds
/// two. No multiply-adds are fused, so the means are those of the portable loops to the bit.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn box_mean_avx2(plane: &mut [f32], window: BoxWindow, out: &mut Vec<f32>) {
    box_mean_loops(plane, window, out)
}

#[inline(always)]
fn box_mean_loops(plane: &mut [f32], window: BoxWindow, out: &mut Vec<f32>) {
    let BoxWindow {
        size,
        channels,
        radius,
    } = window;
    let stride = size * channels;
    debug_assert_eq!(plane.len(), stride * size);
    // along each row, in place (each row is read whole before it is written)
    let mut row = vec![0.0f32; stride];
    for values in plane.chunks_exact_mut(stride) {
        row.copy_from_slice(values);
        window_means(&row, channels, radius, values);
    }
    // down the columns, whole rows at a time, into `out` (every value is written: only a
    // longer `out` is filled first)
    out.resize(plane.len(), 0.0);
    window_means(plane, stride, radius, out);
}

/// `values` as consecutive runs of `width`, each replaced in `means` by the mean of the runs in
/// its window (the `radius` runs on either side, fewer at the ends), value by value: a running
/// f64 sum that each run enters and leaves once.
#[inline(always)]
fn window_means(values: &[f32], width: usize, radius: usize, means: &mut [f32]) {
    let count = values.len() / width;
    let runs = |range: std::ops::Range<usize>| {
        values[range.start * width..range.end * width].chunks_exact(width)
    };
    let mut sums = vec![0.0f64; width];
    let (mut entered, mut left) = (0, 0);
    for (i, mean) in means.chunks_exact_mut(width).enumerate() {
        let (first, end) = (i.saturating_sub(radius), (i + radius + 1).min(count));
        for run in runs(entered..end) {
            sums.iter_mut()
                .zip(run)
                .for_each(|(s, &v)| *s += f64::from(v));
        }
        for run in runs(left..first) {
            sums.iter_mut()
                .zip(run)
                .for_each(|(s, &v)| *s -= f64::from(v));
        }
        (entered, left) = (end, first);
        let scale = 1.0 / (end - first) as f64;
        mean.iter_mut()
            .zip(&sums)
            .for_each(|(m, s)| *m = (s * scale) as f32);
    }
}

/// The most map values a thread keeps between frames (32 MiB of them: a 4K camera's).
const COLUMNS_KEPT: usize = 8 << 20;

/// The guided fit's working planes, kept per thread between frames: a 256² fit holds 6 MB of
/// them, which fresh each time cost more in page faults than the arithmetic.
#[derive(Default)]
struct FitScratch {
    moments: Vec<f32>,
    fits: Vec<f32>,
    means: Vec<f32>,
}

thread_local! {
    static FIT_SCRATCH: RefCell<FitScratch> = RefCell::new(FitScratch::default());
    /// [`FullFrame::finish`]'s maps of every square in camera columns (9 MB for 1280×720, 27 MB
    /// for 3840×2160), kept between frames up to [`COLUMNS_KEPT`] values.
    static COLUMNS_SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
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
    if size == 0 {
        return Ok((Vec::new(), Vec::new()));
    }
    let radius = radius as usize;
    FIT_SCRATCH.with(|scratch| {
        let scratch = &mut *scratch.borrow_mut();
        // per pixel and channel: the guide I, the target Q, I·Q and I·I, side by side, so that
        // one pass of the box filter takes all twelve means
        let moments = &mut scratch.moments;
        moments.clear();
        for (g, t) in guide.pixels().zip(target.pixels()) {
            let i = g.0.map(|v| f32::from(v) / 255.0);
            let q = t.0.map(|v| f32::from(v) / 255.0);
            moments.extend_from_slice(&i);
            moments.extend_from_slice(&q);
            moments.extend_from_slice(&[i[0] * q[0], i[1] * q[1], i[2] * q[2]]);
            moments.extend_from_slice(&[i[0] * i[0], i[1] * i[1], i[2] * i[2]]);
        }
        box_mean(
            moments,
            BoxWindow {
                size,
                channels: 12,
                radius,
            },
            &mut scratch.means,
        );
        // each window's fit, a and b side by side for the second pass
        let fits = &mut scratch.fits;
        fits.clear();
        for m in scratch.means.chunks_exact(12) {
            let (mean_i, mean_q, mean_iq, mean_ii) = (&m[..3], &m[3..6], &m[6..9], &m[9..]);
            let mut ab = [0.0f32; 6];
            for c in 0..3 {
                let variance = (mean_ii[c] - mean_i[c] * mean_i[c]).max(0.0);
                let covariance = mean_iq[c] - mean_i[c] * mean_q[c];
                ab[c] = covariance / (variance + eps);
                ab[3 + c] = mean_q[c] - ab[c] * mean_i[c];
            }
            fits.extend_from_slice(&ab);
        }
        box_mean(
            fits,
            BoxWindow {
                size,
                channels: 6,
                radius,
            },
            &mut scratch.means,
        );
        let (mut a, mut b) = (
            Vec::with_capacity(fits.len() / 2),
            Vec::with_capacity(fits.len() / 2),
        );
        for ab in scratch.means.chunks_exact(6) {
            a.extend_from_slice(&ab[..3]);
            b.extend_from_slice(&ab[3..]);
        }
        Ok((a, b))
    })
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
/// camera-size map is never held whole (for a 36-megapixel frame it would be 0.9 GB), only
/// upsampled along the rows (`size` × the square's side) and then a camera row at a time.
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
        if prepared.width() == 0 {
            return Err(Error::invalid_input(
                "the contract's frame of a square is empty",
            ));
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

    /// One square's maps upsampled along its rows to the square's camera width, with what is
    /// constant down a column folded in: the column's blending weight (for a wide frame, whose
    /// squares overlap side by side) and, in `a`, the 1/255 that turns an 8-bit pixel into a
    /// level. The rows stay at the contract's size: `size` × `side`·3 values each (the length of
    /// `a` and `b`), not camera-sized.
    fn columns(&self, square: &Square, a: &mut [f32], b: &mut [f32]) {
        let side = square.tile.width as usize;
        let stride = square.size * 3;
        let column_weight = |tx: usize| {
            if self.along_width() {
                square.weights[tx] / self.totals[square.tile.left as usize + tx]
            } else {
                1.0
            }
        };
        let weights: Vec<f32> = (0..side).map(column_weight).collect();
        let maps = square
            .a
            .chunks_exact(stride)
            .zip(square.b.chunks_exact(stride));
        let spans = a
            .chunks_exact_mut(side * 3)
            .zip(b.chunks_exact_mut(side * 3));
        for ((map_a, map_b), (span_a, span_b)) in maps.zip(spans) {
            let pixels = span_a.chunks_exact_mut(3).zip(span_b.chunks_exact_mut(3));
            for ((pixel_a, pixel_b), (&(x0, x1, wx), &weight)) in
                pixels.zip(square.taps.iter().zip(&weights))
            {
                let (a0, a1) = (&map_a[x0 * 3..][..3], &map_a[x1 * 3..][..3]);
                let (b0, b1) = (&map_b[x0 * 3..][..3], &map_b[x1 * 3..][..3]);
                for c in 0..3 {
                    pixel_a[c] = (a0[c] + (a1[c] - a0[c]) * wx) * (weight / 255.0);
                    pixel_b[c] = (b0[c] + (b1[c] - b0[c]) * wx) * weight;
                }
            }
        }
    }

    /// The derained frame: each square's `a` and `b` resized bilinearly to its camera size and
    /// applied to `frame`'s own pixels, the squares blended by their weights, then clamped and
    /// rounded to 8 bits. `frame` is the camera frame the squares were cut from.
    ///
    /// A row at a time: each square's two map rows around it are mixed and applied to the row's
    /// pixels in one pass of whole rows, which the compiler vectorises.
    pub fn finish(&self, frame: &RgbImage) -> Result<RgbImage> {
        self.finish_with(frame, FullFrame::assemble)
    }

    /// [`FullFrame::finish`] with the rows assembled by `assemble` (the tests pass the portable
    /// loops).
    fn finish_with(&self, frame: &RgbImage, assemble: Assemble) -> Result<RgbImage> {
        if frame.dimensions() != (self.width, self.height) {
            return Err(Error::invalid_input(format!(
                "the frame is {}x{}, its squares were cut from {}x{}",
                frame.width(),
                frame.height(),
                self.width,
                self.height
            )));
        }
        if self.width == 0 || self.height == 0 {
            return Ok(RgbImage::new(self.width, self.height));
        }
        COLUMNS_SCRATCH.with(|scratch| {
            let scratch = &mut *scratch.borrow_mut();
            let lengths: Vec<usize> = (self.squares.iter())
                .map(|s| s.size * s.tile.width as usize * 3)
                .collect();
            let needed = 2 * lengths.iter().sum::<usize>();
            if scratch.len() < needed {
                scratch.resize(needed, 0.0);
            }
            let mut free = &mut scratch[..needed];
            let mut columns = Vec::with_capacity(self.squares.len());
            for (square, &length) in self.squares.iter().zip(&lengths) {
                let (a, rest) = free.split_at_mut(length);
                let (b, rest) = rest.split_at_mut(length);
                self.columns(square, a, b);
                columns.push((&*a, &*b));
                free = rest;
            }
            let out = assemble(self, frame, &columns);
            if needed > COLUMNS_KEPT {
                // a frame far past a camera's (36 megapixels: 60 MB of maps): not kept per thread
                *scratch = Vec::new();
            }
            Ok(out)
        })
    }

    /// The rows of the frame from each square's [`FullFrame::columns`] maps, compiled for AVX2
    /// where the CPU has it.
    fn assemble(&self, frame: &RgbImage, columns: &[(&[f32], &[f32])]) -> RgbImage {
        #[cfg(target_arch = "x86_64")]
        if host_has_avx2_fma() {
            // SAFETY: the CPU has AVX2 and FMA.
            return unsafe { self.assemble_avx2(frame, columns) };
        }
        self.assemble_rows(frame, columns)
    }

    /// [`FullFrame::assemble`] compiled for AVX2: eight lanes a row loop, not SSE2's four. No
    /// multiply-adds are fused, so the frame is the portable loops' to the bit.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn assemble_avx2(&self, frame: &RgbImage, columns: &[(&[f32], &[f32])]) -> RgbImage {
        self.assemble_rows(frame, columns)
    }

    #[inline(always)]
    fn assemble_rows(&self, frame: &RgbImage, columns: &[(&[f32], &[f32])]) -> RgbImage {
        let width = self.width as usize;
        let camera = frame.as_raw();
        let mut out = RgbImage::new(self.width, self.height);
        let mut row = vec![0.0f32; width * 3];
        for (y, out_row) in out.as_mut().chunks_exact_mut(width * 3).enumerate() {
            row.fill(0.0);
            for (square, &(a, b)) in self.squares.iter().zip(columns) {
                let (top, left) = (square.tile.top as usize, square.tile.left as usize);
                let side = square.tile.width as usize;
                if y < top || y >= top + side {
                    continue;
                }
                // a tall frame's squares overlap one above the other: their weight is the row's
                let weight = if self.along_width() {
                    1.0
                } else {
                    square.weights[y - top] / self.totals[y]
                };
                let (y0, y1, wy) = square.taps[y - top];
                let span = side * 3;
                let (a0, a1) = (&a[y0 * span..][..span], &a[y1 * span..][..span]);
                let (b0, b1) = (&b[y0 * span..][..span], &b[y1 * span..][..span]);
                let square_row = SquareRow {
                    pixels: &camera[(y * width + left) * 3..][..span],
                    a: (a0, a1),
                    b: (b0, b1),
                    wy,
                    weight,
                };
                add_square_row(&mut row[left * 3..][..span], &square_row);
            }
            to_levels(out_row, &row);
        }
        out
    }
}

/// How [`FullFrame::finish_with`] assembles the rows.
type Assemble = fn(&FullFrame, &RgbImage, &[(&[f32], &[f32])]) -> RgbImage;

/// One square's part of a camera row: the row's pixels under the square, the square's two map
/// rows around it (`a`, `b`; [`FullFrame::columns`]), mixed by `wy`, and the row's weight.
struct SquareRow<'a> {
    pixels: &'a [u8],
    a: (&'a [f32], &'a [f32]),
    b: (&'a [f32], &'a [f32]),
    wy: f32,
    weight: f32,
}

/// `sums += weight · (a·pixel + b)` along the row.
#[inline(always)]
fn add_square_row(sums: &mut [f32], row: &SquareRow) {
    let SquareRow {
        pixels,
        a: (a0, a1),
        b: (b0, b1),
        wy,
        weight,
    } = *row;
    for (((sum, &pixel), (&a0, &a1)), (&b0, &b1)) in sums
        .iter_mut()
        .zip(pixels)
        .zip(a0.iter().zip(a1))
        .zip(b0.iter().zip(b1))
    {
        let a = a0 + (a1 - a0) * wy;
        let b = b0 + (b1 - b0) * wy;
        *sum += weight * (a * f32::from(pixel) + b);
    }
}

/// A row of levels as 8-bit values: clamped, then rounded half up (exact for the non-negative
/// values left).
#[inline(always)]
fn to_levels(out: &mut [u8], levels: &[f32]) {
    for (value, level) in out.iter_mut().zip(levels) {
        *value = (level.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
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
        let mut mean = Vec::new();
        let window = |radius| BoxWindow {
            size: 8,
            channels: 1,
            radius,
        };
        box_mean(&mut vec![0.5f32; 64], window(3), &mut mean);
        assert_eq!(mean.len(), 64);
        assert!(mean.iter().all(|v| (v - 0.5).abs() < 1e-6));
        // a single bright pixel spreads over its window only
        let mut spike = vec![0.0f32; 64];
        spike[0] = 1.0;
        box_mean(&mut spike, window(1), &mut mean);
        assert!((mean[0] - 0.25).abs() < 1e-6); // the corner window holds 2x2 pixels
        assert_eq!(mean[3 * 8 + 3], 0.0);
    }

    #[test]
    fn box_means_are_the_means_of_each_clipped_window() {
        let (size, channels) = (11, 3);
        let plane: Vec<f32> = (0..size * size * channels)
            .map(|k| ((k * 37 + 11) % 101) as f32 / 100.0)
            .collect();
        for radius in [0, 1, 3, 12] {
            let mut fast = Vec::new();
            box_mean(
                &mut plane.clone(),
                BoxWindow {
                    size,
                    channels,
                    radius,
                },
                &mut fast,
            );
            assert_eq!(fast.len(), plane.len());
            for (k, got) in fast.iter().enumerate() {
                let (y, x, c) = (k / (size * channels), k / channels % size, k % channels);
                let (ys, xs) = (
                    y.saturating_sub(radius)..(y + radius + 1).min(size),
                    x.saturating_sub(radius)..(x + radius + 1).min(size),
                );
                let values: Vec<f32> = ys
                    .flat_map(|wy| xs.clone().map(move |wx| (wy, wx)))
                    .map(|(wy, wx)| plane[(wy * size + wx) * channels + c])
                    .collect();
                let want = values.iter().sum::<f32>() / values.len() as f32;
                assert!((got - want).abs() < 1e-6, "radius {radius} at {k}");
            }
        }
    }

    #[test]
    fn the_vectorised_loops_are_the_portable_ones_to_the_bit() {
        let (size, channels, radius) = (37, 12, 6);
        let plane: Vec<f32> = (0..size * size * channels)
            .map(|k| ((k * 7919) % 1009) as f32 / 1009.0)
            .collect();
        let (mut fast, mut portable) = (Vec::new(), Vec::new());
        let window = BoxWindow {
            size,
            channels,
            radius,
        };
        box_mean(&mut plane.clone(), window, &mut fast);
        box_mean_loops(&mut plane.clone(), window, &mut portable);
        assert_eq!(fast, portable);

        // the assembly's loops, on whole frames: `the_row_assembly_is_the_pixel_by_pixel_definition`
        let n = 101;
        let levels: Vec<f32> = (0..n).map(|k| k as f32 / 80.0 - 0.1).collect();
        let mut bytes = vec![0u8; n];
        to_levels(&mut bytes, &levels);
        assert_eq!((bytes[0], bytes[n - 1]), (0, 255));
    }

    /// The assembly written pixel by pixel from its definition: every square holding the pixel,
    /// its maps sampled bilinearly there, weighted by the square's blending weight.
    fn assembled_pixel_by_pixel(full: &FullFrame, frame: &RgbImage) -> RgbImage {
        RgbImage::from_fn(full.width, full.height, |x, y| {
            let (x, y) = (x as usize, y as usize);
            let mut value = [0.0f32; 3];
            let mut total = 0.0;
            for square in &full.squares {
                let (left, top) = (square.tile.left as usize, square.tile.top as usize);
                let side = square.tile.width as usize;
                if x < left || x >= left + side || y < top || y >= top + side {
                    continue;
                }
                let (x0, x1, wx) = square.taps[x - left];
                let (y0, y1, wy) = square.taps[y - top];
                let weight = square.weights[if full.along_width() {
                    x - left
                } else {
                    y - top
                }];
                for (c, v) in value.iter_mut().enumerate() {
                    let at = |map: &[f32], row: usize, column: usize| {
                        map[(row * square.size + column) * 3 + c]
                    };
                    let bilinear = |map: &[f32]| {
                        let top = at(map, y0, x0) + (at(map, y0, x1) - at(map, y0, x0)) * wx;
                        let bottom = at(map, y1, x0) + (at(map, y1, x1) - at(map, y1, x0)) * wx;
                        top + (bottom - top) * wy
                    };
                    let level = f32::from(frame.get_pixel(x as u32, y as u32).0[c]) / 255.0;
                    *v += weight * (bilinear(&square.a) * level + bilinear(&square.b));
                }
                total += weight;
            }
            image::Rgb(value.map(|v| ((v / total).clamp(0.0, 1.0) * 255.0).round() as u8))
        })
    }

    #[test]
    fn the_row_assembly_is_the_pixel_by_pixel_definition() {
        for (width, height) in [(100, 64), (64, 150), (48, 48)] {
            let camera = RgbImage::from_fn(width, height, |x, y| {
                image::Rgb([(x * 3 + y) as u8, (y * 5 + 7) as u8, ((x * y) % 251) as u8])
            });
            let full = squares_of(&camera, 24, |k, _| textured(24, k as u32));
            let rows = full.finish(&camera).unwrap();
            // the AVX2 build of the row loops, where the CPU has it, is the portable one's frame
            let portable = full.finish_with(&camera, FullFrame::assemble_rows).unwrap();
            assert_eq!(rows, portable, "{width}x{height}");
            let pixels = assembled_pixel_by_pixel(&full, &camera);
            let worst = largest_difference(&rows, &pixels);
            assert!(
                worst <= Some(1),
                "{width}x{height}: largest difference {worst:?}"
            );
        }
    }

    /// The squares of `camera`, each prepared at `size` (triangle filter) and given the output
    /// `network` makes of it (from the square's index and its prepared frame).
    fn squares_of(
        camera: &RgbImage,
        size: u32,
        network: impl Fn(usize, &RgbImage) -> RgbImage,
    ) -> FullFrame {
        let mut full = FullFrame::new(camera.width(), camera.height());
        for (k, tile) in tiles(camera.width(), camera.height())
            .into_iter()
            .enumerate()
        {
            let filter = crate::contract::ResizeFilter::Triangle;
            let prepared = crate::resize::resize(camera, tile, size, size, filter).unwrap();
            full.add(tile, &prepared, &network(k, &prepared)).unwrap();
        }
        full
    }

    /// The largest difference of two frames' values, in levels (None for empty frames).
    fn largest_difference(a: &RgbImage, b: &RgbImage) -> Option<u8> {
        assert_eq!(a.dimensions(), b.dimensions());
        let pairs = a.as_raw().iter().zip(b.as_raw());
        pairs.map(|(u, v)| u.abs_diff(*v)).max()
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
        // an empty frame has an empty fit, not a panic
        let empty = RgbImage::new(0, 0);
        let (a, b) = guided_coefficients(&empty, &empty, 2, 1e-6).unwrap();
        assert!(a.is_empty() && b.is_empty());
    }

    #[test]
    fn an_untouched_square_frame_comes_back_as_it_was() {
        let frame = textured(64, 3);
        let mut full = FullFrame::new(64, 64);
        full.add(tiles(64, 64)[0], &frame, &frame).unwrap();
        let out = full.finish(&frame).unwrap();
        let worst = largest_difference(&out, &frame);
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
        // empty squares and frames are refused or empty, never a panic
        let empty = RgbImage::new(0, 0);
        assert!(full.add(tiles(64, 64)[0], &empty, &empty).is_err());
        let nothing = FullFrame::new(0, 0);
        assert_eq!(nothing.finish(&empty).unwrap().dimensions(), (0, 0));
    }

    #[test]
    fn a_uniform_correction_applies_to_the_camera_pixels_of_every_square() {
        // the "network" darkens every pixel of its frame by 20 levels: the camera frame, larger
        // than the network's and wider (or taller) than a square, comes back 20 levels darker
        for (width, height) in [(96, 64), (64, 150)] {
            let camera = RgbImage::from_fn(width, height, |x, y| {
                image::Rgb([(x + 40) as u8, (y + 30) as u8, ((x + y) % 90 + 60) as u8])
            });
            let full = squares_of(&camera, 32, |_, prepared| {
                let mut derained = prepared.clone();
                derained
                    .pixels_mut()
                    .for_each(|p| p.0.iter_mut().for_each(|v| *v -= 20));
                derained
            });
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
