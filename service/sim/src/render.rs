//! Drawing the world as the camera sees it: 640 x 480 RGB, top down, flat colours.

use image::{Rgb, RgbImage};

use crate::world::{wall_segments, Bin, BlockState, Colour, World, BLOCK_HALF, TABLE_H, TABLE_W};

/// The camera's frame size (the camera process's default).
pub const WIDTH: u32 = 640;
pub const HEIGHT: u32 = 480;
const PX: f64 = WIDTH as f64 / TABLE_W;

const TABLE: [u8; 3] = [214, 205, 186];
const WALL: [u8; 3] = [70, 70, 78];
const BIN_FLOOR: [u8; 3] = [236, 230, 214];
const GRIPPER: [u8; 3] = [25, 25, 30];

/// Every bin's rim. Rims in the bins' own colours (a first version of the six-bin world) kept
/// the sim policy from learning the reach at all (docs/training.md, "The bins' colours hid the
/// block"), so the colour that names a bin is a small tag beyond its far edge.
pub const BIN_RIM: [u8; 3] = [120, 88, 56];

/// Where a bin's name tag is drawn, `(x_min, y_min, x_max, y_max)`: centred above the bin,
/// between it and the table's far edge.
pub fn tag_rect(b: Bin) -> (f64, f64, f64, f64) {
    let (x0, y0, x1, _) = b.rect();
    let cx = 0.5 * (x0 + x1);
    (cx - 0.02, y0 - 0.045, cx + 0.02, y0 - 0.015)
}

/// The colour of the tag that names a bin.
pub fn tag_rgb(b: Bin) -> [u8; 3] {
    match b {
        Bin::Yellow => [225, 195, 40],
        Bin::Orange => [235, 125, 30],
        Bin::Purple => [125, 55, 165],
        Bin::Cyan => [40, 180, 200],
        Bin::Pink => [235, 120, 175],
        Bin::Brown => [120, 80, 45],
    }
}

fn block_rgb(c: Colour) -> [u8; 3] {
    match c {
        Colour::Red => [205, 40, 40],
        Colour::Green => [40, 160, 60],
        Colour::Blue => [40, 70, 205],
    }
}

/// Fill the pixels whose centres satisfy `inside` (in table units), within a box.
fn fill(img: &mut RgbImage, bx: (f64, f64, f64, f64), rgb: [u8; 3], inside: impl Fn(f64, f64) -> bool) {
    let (x0, y0, x1, y1) = bx;
    let px0 = ((x0 * PX).floor().max(0.0)) as u32;
    let py0 = ((y0 * PX).floor().max(0.0)) as u32;
    let px1 = ((x1 * PX).ceil() as u32).min(WIDTH);
    let py1 = ((y1 * PX).ceil() as u32).min(HEIGHT);
    for py in py0..py1 {
        for px in px0..px1 {
            let (x, y) = ((px as f64 + 0.5) / PX, (py as f64 + 0.5) / PX);
            if inside(x, y) {
                img.put_pixel(px, py, Rgb(rgb));
            }
        }
    }
}

fn rect(img: &mut RgbImage, r: (f64, f64, f64, f64), rgb: [u8; 3]) {
    fill(img, r, rgb, |x, y| x >= r.0 && x < r.2 && y >= r.1 && y < r.3);
}

fn disc(img: &mut RgbImage, c: (f64, f64), r_out: f64, r_in: f64, rgb: [u8; 3]) {
    let bx = (c.0 - r_out, c.1 - r_out, c.0 + r_out, c.1 + r_out);
    fill(img, bx, rgb, |x, y| {
        let d = (x - c.0).hypot(y - c.1);
        d < r_out && d >= r_in
    });
}

fn block(img: &mut RgbImage, c: (f64, f64), colour: Colour) {
    let h = BLOCK_HALF;
    rect(img, (c.0 - h, c.1 - h, c.0 + h, c.1 + h), block_rgb(colour));
}

/// Render `w` into `img` (resized to 640 x 480 if it is not).
pub fn render_into(w: &World, img: &mut RgbImage) {
    if img.dimensions() != (WIDTH, HEIGHT) {
        *img = RgbImage::new(WIDTH, HEIGHT);
    }
    for p in img.pixels_mut() {
        *p = Rgb(TABLE);
    }
    for bin in Bin::ALL {
        let (x0, y0, x1, y1) = bin.rect();
        rect(img, (x0, y0, x1, y1), BIN_RIM);
        let t = 0.012;
        rect(img, (x0 + t, y0 + t, x1 - t, y1 - t), BIN_FLOOR);
        rect(img, tag_rect(bin), tag_rgb(bin));
    }
    for seg in wall_segments() {
        rect(img, seg, WALL);
    }
    for (i, b) in w.blocks.iter().enumerate() {
        match *b {
            BlockState::Table(x, y) | BlockState::InBin(_, x, y) => block(img, (x, y), Colour::ALL[i]),
            BlockState::Held => {}
        }
    }
    if let Some(i) = w.held() {
        block(img, w.gripper, Colour::ALL[i]);
    }
    if w.closed {
        disc(img, w.gripper, 0.016, 0.0, GRIPPER);
    } else {
        disc(img, w.gripper, 0.02, 0.011, GRIPPER);
    }
    debug_assert!(TABLE_H * PX == HEIGHT as f64);
}

pub fn render(w: &World) -> RgbImage {
    let mut img = RgbImage::new(WIDTH, HEIGHT);
    render_into(w, &mut img);
    img
}
