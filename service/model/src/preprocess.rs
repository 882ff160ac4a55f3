//! Views and preprocessing (docs/model.md section 2): the whole frame plus a 3 x 3 grid, each
//! cropped first and then resized to `S x S` with Pillow's antialiased BILINEAR
//! convolution (fast_image_resize's SIMD implementation of the same filter), then scaled
//! to [0, 1] and normalised with CLIP's mean and std into `(10, 3, S, S)` f32.
//!
//! Frames are read in place through [`FrameRef`]: any row stride, RGB8 or BGR8, so a frame
//! in shared memory is never copied whole.

use fast_image_resize::images::{TypedCroppedImage, TypedImage};
use fast_image_resize::pixels::U8x3;
use fast_image_resize::{FilterType, ImageView, ResizeAlg, ResizeOptions, Resizer};

use crate::config::N_VIEWS;
use crate::error::{ModelError, Result};

// The digits of docs/model.md, rounded to f32 exactly as the reference does.
#[allow(clippy::excessive_precision)]
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
#[allow(clippy::excessive_precision)]
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];

/// Channel order of an 8-bit, 3-channel frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    Rgb8,
    Bgr8,
}

/// A borrowed camera frame: `height` rows of `stride` bytes, each starting with `width`
/// 3-byte pixels.
#[derive(Debug, Clone, Copy)]
pub struct FrameRef<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub stride: usize,
    pub format: PixelFormat,
}

impl<'a> FrameRef<'a> {
    /// A tightly packed RGB8 frame.
    pub fn rgb(data: &'a [u8], width: usize, height: usize) -> Self {
        Self { data, width, height, stride: width * 3, format: PixelFormat::Rgb8 }
    }

    /// Check sizes: at least 3 x 3 pixels per local crop, stride and buffer large enough.
    pub fn validate(&self) -> Result<()> {
        if self.width < 9 || self.height < 9 {
            return Err(ModelError::Frame(format!(
                "{} x {} is too small: at least 9 x 9 (3 x 3 per local crop)",
                self.width, self.height
            )));
        }
        if self.stride < self.width * 3 {
            return Err(ModelError::Frame(format!(
                "row stride {} is shorter than a row of {} pixels ({} bytes)",
                self.stride,
                self.width,
                self.width * 3
            )));
        }
        let need = self.stride * (self.height - 1) + self.width * 3;
        if self.data.len() < need {
            return Err(ModelError::Frame(format!(
                "{} bytes for {} x {} with stride {}: needs {need}",
                self.data.len(),
                self.width,
                self.height,
                self.stride
            )));
        }
        Ok(())
    }

    /// The pixels as packed RGB8 (`width * height * 3` bytes): rows without their padding,
    /// BGR swapped. For a frame that passed [`validate`](Self::validate).
    pub fn packed_rgb(&self) -> Vec<u8> {
        let row = self.width * 3;
        let mut out = Vec::with_capacity(row * self.height);
        for y in 0..self.height {
            let r = &self.data[y * self.stride..y * self.stride + row];
            match self.format {
                PixelFormat::Rgb8 => out.extend_from_slice(r),
                PixelFormat::Bgr8 => out.extend(r.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0]])),
            }
        }
        out
    }
}

/// `(left, top, width, height)` of the 10 views: whole frame, then the 3 x 3 grid row-major
/// with edges `round(i * H / 3)` and `round(j * W / 3)`.
pub fn view_boxes(height: usize, width: usize) -> [(usize, usize, usize, usize); N_VIEWS] {
    // i * n / 3 has a fractional part of 0, 1/3 or 2/3, never a tie: round = (i n + 1) div 3.
    let edge = |i: usize, n: usize| (i * n + 1) / 3;
    let mut out = [(0, 0, width, height); N_VIEWS];
    for i in 0..3 {
        for j in 0..3 {
            let (t, b) = (edge(i, height), edge(i + 1, height));
            let (l, r) = (edge(j, width), edge(j + 1, width));
            out[1 + 3 * i + j] = (l, t, r - l, b - t);
        }
    }
    out
}

/// [`ImageView`] over a strided frame in place.
struct StridedView<'a> {
    frame: FrameRef<'a>,
}

// SAFETY: ImageView asks that `iter_rows` yield rows of exactly `width()` pixels for rows
// `start_row..height()`: each row is `width * 3` bytes of the frame, which
// `FrameRef::validate` (called before a view is made) checked lie inside `data`.
unsafe impl ImageView for StridedView<'_> {
    type Pixel = U8x3;

    fn width(&self) -> u32 {
        self.frame.width as u32
    }

    fn height(&self) -> u32 {
        self.frame.height as u32
    }

    fn iter_rows(&self, start_row: u32) -> impl Iterator<Item = &[U8x3]> {
        let f = self.frame;
        (start_row as usize..f.height).map(move |y| {
            let row = &f.data[y * f.stride..y * f.stride + f.width * 3];
            // SAFETY: U8x3 is a repr(C) [u8; 3] with alignment 1, so any byte slice whose
            // length is a multiple of 3 is a valid slice of it.
            let (head, px, tail) = unsafe { row.align_to::<U8x3>() };
            debug_assert!(head.is_empty() && tail.is_empty());
            px
        })
    }
}

/// The preprocessing output.
#[derive(Debug, Clone)]
pub struct Views {
    /// Edge length `S` of each view.
    pub size: usize,
    /// `(10, S, S, 3)` u8 in RGB order, the resized views before normalisation.
    pub views_u8: Vec<u8>,
    /// `(10, 3, S, S)` f32, CLIP-normalised.
    pub pixel_values: Vec<f32>,
}

/// Reusable preprocessor (keeps the resizer's scratch buffers between frames).
pub struct Preprocessor {
    size: usize,
    resizer: Resizer,
    lut: [[f32; 256]; 3],
    scratch: TypedImage<'static, U8x3>,
}

impl Preprocessor {
    pub fn new(size: usize) -> Self {
        let mut lut = [[0f32; 256]; 3];
        for (c, table) in lut.iter_mut().enumerate() {
            for (v, out) in table.iter_mut().enumerate() {
                // The reference's op order: u8 -> f32, / 255, - mean, / std (all f32).
                *out = (v as f32 / 255.0 - CLIP_MEAN[c]) / CLIP_STD[c];
            }
        }
        Self { size, resizer: Resizer::new(), lut, scratch: TypedImage::new(size as u32, size as u32) }
    }

    /// Resize the 10 views of `frame` and normalise them.
    pub fn run(&mut self, frame: &FrameRef<'_>) -> Result<Views> {
        frame.validate()?;
        let s = self.size;
        let plane = s * s;
        let mut views_u8 = vec![0u8; N_VIEWS * plane * 3];
        let mut pixel_values = vec![0f32; N_VIEWS * 3 * plane];
        let src = StridedView { frame: *frame };
        let opts = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
        // RGB output channel c reads source channel order[c].
        let order = match frame.format {
            PixelFormat::Rgb8 => [0, 1, 2],
            PixelFormat::Bgr8 => [2, 1, 0],
        };
        for (v, (l, t, w, h)) in view_boxes(frame.height, frame.width).into_iter().enumerate() {
            let crop = TypedCroppedImage::from_ref(&src, l as u32, t as u32, w as u32, h as u32)
                .map_err(|e| ModelError::Frame(format!("view {v} crop: {e}")))?;
            self.resizer
                .resize_typed(&crop, &mut self.scratch, &opts)
                .map_err(|e| ModelError::Frame(format!("view {v} resize: {e}")))?;
            let u8_out = &mut views_u8[v * plane * 3..(v + 1) * plane * 3];
            for (o, p) in u8_out.chunks_exact_mut(3).zip(self.scratch.pixels()) {
                o.copy_from_slice(&[p.0[order[0]], p.0[order[1]], p.0[order[2]]]);
            }
            self.normalize_view(u8_out, &mut pixel_values[v * 3 * plane..(v + 1) * 3 * plane]);
        }
        Ok(Views { size: s, views_u8, pixel_values })
    }

    /// Normalise u8 views `(n, S, S, 3)` RGB into `(n, 3, S, S)` f32.
    pub fn normalize(&self, views_u8: &[u8]) -> Vec<f32> {
        let mut out = vec![0f32; views_u8.len()];
        let per = self.size * self.size * 3;
        for (src, dst) in views_u8.chunks(per).zip(out.chunks_mut(per)) {
            self.normalize_view(src, dst);
        }
        out
    }

    fn normalize_view(&self, rgb: &[u8], out: &mut [f32]) {
        let plane = rgb.len() / 3;
        let (r_plane, rest) = out.split_at_mut(plane);
        let (g_plane, b_plane) = rest.split_at_mut(plane);
        for (i, p) in rgb.chunks_exact(3).enumerate() {
            r_plane[i] = self.lut[0][p[0] as usize];
            g_plane[i] = self.lut[1][p[1] as usize];
            b_plane[i] = self.lut[2][p[2] as usize];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_of_480_by_640() {
        let b = view_boxes(480, 640);
        assert_eq!(b[0], (0, 0, 640, 480));
        assert_eq!(&b[1..4], &[(0, 0, 213, 160), (213, 0, 214, 160), (427, 0, 213, 160)]);
        assert_eq!(b[9], (427, 320, 213, 160));
        // 100 x 100: edges 0, 33, 67, 100.
        assert_eq!(view_boxes(100, 100)[5], (33, 33, 34, 34));
    }

    #[test]
    fn stride_padding_and_bgr_give_the_same_views() {
        let (w, h) = (37, 23);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
        let mut pre = Preprocessor::new(16);
        let a = pre.run(&FrameRef::rgb(&rgb, w, h)).unwrap();
        let stride = w * 3 + 5;
        let mut padded = vec![0xAAu8; stride * h];
        let mut bgr = vec![0u8; stride * h];
        for y in 0..h {
            padded[y * stride..y * stride + w * 3].copy_from_slice(&rgb[y * w * 3..(y + 1) * w * 3]);
            for x in 0..w {
                for c in 0..3 {
                    bgr[y * stride + 3 * x + c] = rgb[(y * w + x) * 3 + 2 - c];
                }
            }
        }
        let b = pre.run(&FrameRef { data: &padded, width: w, height: h, stride, format: PixelFormat::Rgb8 }).unwrap();
        let c = pre.run(&FrameRef { data: &bgr, width: w, height: h, stride, format: PixelFormat::Bgr8 }).unwrap();
        assert_eq!(a.views_u8, b.views_u8);
        assert_eq!(a.views_u8, c.views_u8);
        assert_eq!(a.pixel_values, c.pixel_values);
    }

    #[test]
    fn bad_frames_are_refused() {
        let mut pre = Preprocessor::new(16);
        let buf = vec![0u8; 8 * 8 * 3];
        assert!(matches!(pre.run(&FrameRef::rgb(&buf, 8, 8)), Err(ModelError::Frame(_))));
        let buf = vec![0u8; 10 * 10 * 3 - 1];
        assert!(matches!(pre.run(&FrameRef::rgb(&buf, 10, 10)), Err(ModelError::Frame(_))));
        let buf = vec![0u8; 10 * 10 * 3];
        let f = FrameRef { data: &buf, width: 10, height: 10, stride: 29, format: PixelFormat::Rgb8 };
        assert!(matches!(pre.run(&f), Err(ModelError::Frame(_))));
    }

    #[test]
    fn uniform_frame_gives_uniform_normalised_views() {
        let buf = vec![200u8; 30 * 20 * 3];
        let v = Preprocessor::new(8).run(&FrameRef::rgb(&buf, 30, 20)).unwrap();
        assert!(v.views_u8.iter().all(|&x| x == 200));
        let want = (200.0f32 / 255.0 - CLIP_MEAN[2]) / CLIP_STD[2];
        assert_eq!(v.pixel_values[2 * 64 + 5], want);
    }
}
