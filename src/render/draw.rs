//! Drawing a [`Clip`]: skeletons as bones between joint positions, projected orthographically
//! from the front (looking at the person's face, x to the right) and from the side (the
//! person's right, facing right), at one fixed scale for the whole clip so panels compare.
//!
//! The truth is drawn first in broad strokes, the forecast over it in thin ones, so both show
//! even where they coincide (at 0 ms they are the same pose). Everything is drawn into an RGB
//! buffer with plotters' bitmap backend and the font compiled into the binary, then encoded
//! with `image` (PNG; GIF for the animation).

use std::path::Path;

use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, RgbImage, RgbaImage};
use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};

use super::{Clip, RenderError, STRIP_MS};
use crate::data::skeleton::{FULL_DIM, H36M, PARENT};

/// DejaVu Sans cut to ASCII, as `posecast plot-log` uses it.
const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans-subset.ttf");
const FAMILY: &str = "sans-serif";

/// The truth (and the observed frames).
pub const TRUTH: RGBColor = RGBColor(70, 110, 200);
/// The forecast.
pub const FORECAST: RGBColor = RGBColor(230, 80, 20);
const GROUND: RGBColor = RGBColor(215, 215, 215);
const TEXT: RGBColor = RGBColor(40, 40, 40);

/// The two projections: screen x from the pose, screen y is always the pose's y (up).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum View {
    Front,
    Side,
}

impl View {
    fn name(self) -> &'static str {
        match self {
            View::Front => "front",
            View::Side => "side",
        }
    }

    fn horizontal(self, p: [f32; 3]) -> f32 {
        match self {
            View::Front => p[0],
            View::Side => p[2],
        }
    }
}

/// A panel's place on the image and the clip's scale.
#[derive(Clone, Copy)]
struct Panel {
    x: i32,
    y: i32,
    w: i32,
    h: i32,
}

/// Millimetres per pixel-less unit: the span every panel shows vertically, and its centre.
/// Human3.6M skeletons reach from the feet (about -950 mm) to the head (about +750 mm).
const SPAN_MM: f32 = 1900.0;
const CENTRE_Y_MM: f32 = -100.0;

fn joint(pose: &[f32; FULL_DIM], j: usize) -> [f32; 3] {
    [pose[3 * j], pose[3 * j + 1], pose[3 * j + 2]]
}

/// The bones among `joints` (32-joint indices): each joint but the root joined to its nearest
/// ancestor among them, which for all 32 is its parent. For the 17 of H36M-17 an ancestor that
/// is not drawn but duplicates a drawn joint stands for it (the shoulders hang from joints 16
/// and 24, which sit on the thorax, 13), so the shoulders join the thorax, not the spine.
/// Zero-length bones are skipped when drawn (duplicated joints sit on their sources).
fn bones(joints: &[usize]) -> impl Iterator<Item = (usize, usize)> + '_ {
    let drawn = move |a: usize| {
        if joints.contains(&a) {
            return Some(a);
        }
        H36M.duplicates.iter().find(|&&(d, _)| d == a).map(|&(_, s)| s).filter(|s| joints.contains(s))
    };
    joints.iter().filter_map(move |&j| {
        let mut a = *PARENT.get(j)?;
        while a >= 0 {
            if let Some(d) = drawn(a as usize) {
                return Some((d, j));
            }
            a = PARENT[a as usize];
        }
        None
    })
}

fn project(panel: Panel, view: View, p: [f32; 3]) -> (i32, i32) {
    let scale = (panel.h as f32 - 24.0) / SPAN_MM;
    let cx = panel.x as f32 + panel.w as f32 / 2.0;
    let cy = panel.y as f32 + 12.0 + (panel.h as f32 - 24.0) / 2.0;
    ((cx + view.horizontal(p) * scale).round() as i32, (cy - (p[1] - CENTRE_Y_MM) * scale).round() as i32)
}

fn skeleton<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    panel: Panel,
    view: View,
    pose: &[f32; FULL_DIM],
    joints: &[usize],
    style: ShapeStyle,
) -> Result<(), String> {
    for (a, b) in bones(joints) {
        let (pa, pb) = (joint(pose, a), joint(pose, b));
        if pa == pb {
            continue;
        }
        let line = PathElement::new(vec![project(panel, view, pa), project(panel, view, pb)], style);
        area.draw(&line).map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// One panel: the ground under the truth's lowest joint, the truth, the forecast over it, a label.
fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    at: Panel,
    view: View,
    truth: &[f32; FULL_DIM],
    forecast: Option<&[f32; FULL_DIM]>,
    joints: &[usize],
    label: &str,
) -> Result<(), String> {
    let floor = joints.iter().map(|&j| truth[3 * j + 1]).fold(f32::INFINITY, f32::min);
    let (_, gy) = project(at, view, [0.0, floor, 0.0]);
    let ground = PathElement::new(vec![(at.x + 8, gy + 3), (at.x + at.w - 8, gy + 3)], GROUND.stroke_width(2));
    area.draw(&ground).map_err(|e| e.to_string())?;
    skeleton(area, at, view, truth, joints, TRUTH.stroke_width(6))?;
    if let Some(f) = forecast {
        skeleton(area, at, view, f, joints, FORECAST.stroke_width(2))?;
    }
    let style = (FAMILY, 13).into_font().color(&TEXT);
    area.draw_text(label, &style, (at.x + 6, at.y + 4)).map_err(|e| e.to_string())?;
    Ok(())
}

fn font() -> Result<(), String> {
    // A second registration of the family is harmless.
    register_font(FAMILY, FontStyle::Normal, FONT).map_err(|_| "the built-in font does not parse".to_string())
}

/// Strip geometry: one column per horizon the clip reaches, two rows (front, side).
pub const PANEL_W: u32 = 180;
pub const PANEL_H: u32 = 260;
pub const HEADER_H: u32 = 58;
pub const FOOTER_H: u32 = 30;

/// The horizons of [`STRIP_MS`] this clip reaches.
pub fn strip_columns(clip: &Clip) -> Vec<u32> {
    STRIP_MS.iter().copied().filter(|&ms| clip.at_ms(ms).is_some()).collect()
}

/// The strip's size in pixels.
pub fn strip_size(clip: &Clip) -> (u32, u32) {
    (PANEL_W * strip_columns(clip).len() as u32, HEADER_H + 2 * PANEL_H + FOOTER_H)
}

/// Where panel (row, column) of the strip lies: x, y, width, height.
pub fn strip_panel(row: usize, col: usize) -> (u32, u32, u32, u32) {
    (col as u32 * PANEL_W, HEADER_H + row as u32 * PANEL_H, PANEL_W, PANEL_H)
}

/// The strip as an RGB image.
pub fn strip(clip: &Clip) -> Result<RgbImage, String> {
    font()?;
    let cols = strip_columns(clip);
    let (w, h) = strip_size(clip);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let title = format!("{}: {}", clip.model, clip.title);
        root.draw_text(&title, &(FAMILY, 17).into_font().color(&TEXT), (8, 6)).map_err(|e| e.to_string())?;
        for (c, &ms) in cols.iter().enumerate() {
            let label = if ms == 0 { "0 ms (last observed)".to_string() } else { format!("+{ms} ms") };
            let style = (FAMILY, 15).into_font().color(&TEXT);
            root.draw_text(&label, &style, (c as i32 * PANEL_W as i32 + 8, 34)).map_err(|e| e.to_string())?;
        }
        for (r, view) in [View::Front, View::Side].into_iter().enumerate() {
            for (c, &ms) in cols.iter().enumerate() {
                let Some((truth, forecast)) = clip.at_ms(ms) else { continue };
                let (x, y, pw, ph) = strip_panel(r, c);
                let at = Panel { x: x as i32, y: y as i32, w: pw as i32, h: ph as i32 };
                panel(&root, at, view, truth, Some(forecast), clip.joints, view.name())?;
            }
        }
        let y = (HEADER_H + 2 * PANEL_H) as i32 + 14;
        for (i, (color, what)) in [(TRUTH, "truth (observed, then what followed)"), (FORECAST, "forecast")].into_iter().enumerate() {
            let x = 10 + i as i32 * 330;
            let width = if color == TRUTH { 6 } else { 2 };
            root.draw(&PathElement::new(vec![(x, y), (x + 26, y)], color.stroke_width(width))).map_err(|e| e.to_string())?;
            let style = (FAMILY, 14).into_font().color(&TEXT).pos(plotters::style::text_anchor::Pos::new(
                plotters::style::text_anchor::HPos::Left,
                plotters::style::text_anchor::VPos::Center,
            ));
            root.draw_text(what, &style, (x + 34, y)).map_err(|e| e.to_string())?;
        }
        root.present().map_err(|e| e.to_string())?;
    }
    RgbImage::from_raw(w, h, buf).ok_or_else(|| "the drawing buffer has the wrong size".to_string())
}

/// Write the strip as a PNG.
pub fn write_strip(clip: &Clip, path: &Path) -> Result<(), RenderError> {
    let fail = |why: String| RenderError::Draw { path: path.display().to_string(), why };
    strip(clip).map_err(fail)?.save_with_format(path, image::ImageFormat::Png).map_err(|e| fail(e.to_string()))
}

/// Animation geometry: front and side side by side, a caption above.
pub const GIF_PANEL_W: u32 = 240;
pub const GIF_PANEL_H: u32 = 300;
pub const GIF_HEADER_H: u32 = 44;

/// The frames of the animation: every frame of the window, the observed ones (truth only)
/// then the forecast ones (forecast over truth).
pub fn animation(clip: &Clip) -> Result<Vec<RgbImage>, String> {
    font()?;
    let (w, h) = (2 * GIF_PANEL_W, GIF_HEADER_H + GIF_PANEL_H);
    let mut frames = Vec::with_capacity(clip.truth.len());
    let n_in = clip.input_n as i64;
    for (i, truth) in clip.truth.iter().enumerate() {
        let mut buf = vec![0u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            root.fill(&WHITE).map_err(|e| e.to_string())?;
            let step = i as i64 - (n_in - 1);
            let ms = step * clip.frame_ms as i64;
            let (forecast, caption) = match step {
                s if s <= 0 => (None, format!("observed, {ms} ms")),
                s => (clip.forecast.get(s as usize - 1), format!("forecast over truth, +{ms} ms")),
            };
            let style = (FAMILY, 14).into_font().color(&TEXT);
            root.draw_text(&clip.title, &style, (6, 4)).map_err(|e| e.to_string())?;
            root.draw_text(&caption, &(FAMILY, 16).into_font().color(&TEXT), (6, 22)).map_err(|e| e.to_string())?;
            for (c, view) in [View::Front, View::Side].into_iter().enumerate() {
                let at = Panel { x: (c as u32 * GIF_PANEL_W) as i32, y: GIF_HEADER_H as i32, w: GIF_PANEL_W as i32, h: GIF_PANEL_H as i32 };
                panel(&root, at, view, truth, forecast, clip.joints, view.name())?;
            }
            root.present().map_err(|e| e.to_string())?;
        }
        frames.push(RgbImage::from_raw(w, h, buf).ok_or_else(|| "the drawing buffer has the wrong size".to_string())?);
    }
    Ok(frames)
}

/// Write the animation as a looping GIF at the clip's frame rate, holding the last frame.
pub fn write_gif(clip: &Clip, path: &Path) -> Result<(), RenderError> {
    let fail = |why: String| RenderError::Draw { path: path.display().to_string(), why };
    let frames = animation(clip).map_err(fail)?;
    let file = std::fs::File::create(path).map_err(|e| fail(e.to_string()))?;
    // Speed 10 of 1-30: the palette of a few flat colours needs no finer quantisation.
    let mut gif = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
    gif.set_repeat(Repeat::Infinite).map_err(|e| fail(e.to_string()))?;
    let last = frames.len().saturating_sub(1);
    for (i, f) in frames.into_iter().enumerate() {
        let ms = if i == last { 1000 } else { clip.frame_ms };
        let rgba: RgbaImage = image::DynamicImage::ImageRgb8(f).to_rgba8();
        gif.encode_frame(Frame::from_parts(rgba, 0, 0, Delay::from_numer_denom_ms(ms, 1))).map_err(|e| fail(e.to_string()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::fk::forward_kinematics;
    use crate::data::skeleton::{EXPMAP_VALUES, H36M17, JOINTS};

    /// A clip of a swinging pose: truth frames bend the right knee a little more each frame.
    fn clip(forecast_offset_mm: f32) -> Clip {
        let pose = |t: usize| {
            let mut frame = [0f64; EXPMAP_VALUES];
            frame[3 + 3 * 3] = 0.05 * t as f64; // right knee
            frame[3 + 3 * 18] = 0.04 * t as f64; // left elbow
            let xyz = forward_kinematics(&frame);
            let mut p = [0f32; FULL_DIM];
            for (d, s) in p.iter_mut().zip(xyz) {
                *d = s as f32;
            }
            p
        };
        let truth: Vec<_> = (0..35).map(pose).collect();
        let forecast = truth[10..]
            .iter()
            .map(|p| {
                let mut f = *p;
                for j in 2..JOINTS {
                    f[3 * j + 2] += forecast_offset_mm;
                    f[3 * j] += forecast_offset_mm;
                }
                f
            })
            .collect();
        Clip { title: "test clip".into(), model: "m".into(), input_n: 10, frame_ms: 40, joints: H36M.scored, truth, forecast }
    }

    #[test]
    fn bones_join_each_drawn_joint_to_its_nearest_drawn_ancestor() {
        let all: Vec<_> = bones(H36M.scored).collect();
        let parents: Vec<_> = (0..JOINTS).filter(|&j| PARENT[j] >= 0).map(|j| (PARENT[j] as usize, j)).collect();
        assert_eq!(all, parents);
        let h17: Vec<_> = bones(H36M17.scored).collect();
        let legs = [(0, 1), (1, 2), (2, 3), (0, 6), (6, 7), (7, 8)];
        let spine = [(0, 12), (12, 13), (13, 14), (14, 15)];
        // The shoulders from the thorax (13), through the joints that duplicate it.
        let arms = [(13, 17), (17, 18), (18, 19), (13, 25), (25, 26), (26, 27)];
        assert_eq!(h17, [&legs[..], &spine, &arms].concat());
    }

    fn count_in(img: &RgbImage, (x0, y0, w, h): (u32, u32, u32, u32), c: RGBColor) -> usize {
        (y0..y0 + h).flat_map(|y| (x0..x0 + w).map(move |x| (x, y))).filter(|&(x, y)| img.get_pixel(x, y).0 == [c.0, c.1, c.2]).count()
    }

    #[test]
    fn strip_has_its_size_and_both_colours_in_every_panel() {
        let img = strip(&clip(80.0)).unwrap();
        assert_eq!(img.dimensions(), (7 * PANEL_W, HEADER_H + 2 * PANEL_H + FOOTER_H));
        for row in 0..2 {
            for col in 0..7 {
                let at = strip_panel(row, col);
                let (t, f) = (count_in(&img, at, TRUTH), count_in(&img, at, FORECAST));
                assert!(t > 150, "panel {row},{col}: {t} truth pixels");
                assert!(f > 40, "panel {row},{col}: {f} forecast pixels");
            }
        }
    }

    #[test]
    fn a_perfect_forecast_draws_differently_from_a_wrong_one() {
        let (exact, off) = (strip(&clip(0.0)).unwrap(), strip(&clip(120.0)).unwrap());
        assert_eq!(exact.dimensions(), off.dimensions());
        // The 0 ms column is the same pose either way; every later panel differs.
        for row in 0..2 {
            let (x, y, w, h) = strip_panel(row, 0);
            let same = (y..y + h).all(|yy| (x..x + w).all(|xx| exact.get_pixel(xx, yy) == off.get_pixel(xx, yy)));
            assert!(same, "row {row}: the last observed frame does not depend on the forecast");
            for col in 1..7 {
                let (x, y, w, h) = strip_panel(row, col);
                let differing = (y..y + h)
                    .flat_map(|yy| (x..x + w).map(move |xx| (xx, yy)))
                    .filter(|&(xx, yy)| exact.get_pixel(xx, yy) != off.get_pixel(xx, yy))
                    .count();
                assert!(differing > 100, "panel {row},{col}: only {differing} pixels differ");
            }
        }
        // A perfect forecast runs along the middle of the truth's broad strokes and covers them;
        // a wrong one lies beside them and leaves more of the truth to see.
        for col in 1..7 {
            let at = strip_panel(0, col);
            assert!(count_in(&off, at, TRUTH) > count_in(&exact, at, TRUTH), "panel 0,{col}");
        }
    }

    #[test]
    fn a_shorter_model_gets_the_columns_it_reaches() {
        let mut c = clip(10.0);
        c.forecast.truncate(10);
        c.truth.truncate(20);
        assert_eq!(strip_columns(&c), vec![0, 80, 160, 320, 400]);
        assert_eq!(strip(&c).unwrap().width(), 5 * PANEL_W);
    }

    #[test]
    fn animation_covers_the_window_and_writes_a_gif() {
        let c = clip(50.0);
        let frames = animation(&c).unwrap();
        assert_eq!(frames.len(), 35);
        // Observed frames show the truth only; forecast frames both colours.
        let whole = (0, 0, 2 * GIF_PANEL_W, GIF_HEADER_H + GIF_PANEL_H);
        assert_eq!(count_in(&frames[5], whole, FORECAST), 0);
        assert!(count_in(&frames[20], whole, FORECAST) > 50);
        assert!(count_in(&frames[20], whole, TRUTH) > 200);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.gif");
        write_gif(&c, &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes.starts_with(b"GIF89a"), "not a GIF");
        let decoded = image::codecs::gif::GifDecoder::new(std::io::Cursor::new(bytes)).unwrap();
        assert_eq!(image::AnimationDecoder::into_frames(decoded).count(), 35);
    }
}
