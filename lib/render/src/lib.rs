//! # defgrasp-render
//!
//! A small software rasteriser for report pictures in the spirit of the paper's Fig. 3: the
//! boundary triangles of an object, optionally deformed, coloured by a per-vertex field (stress,
//! displacement norm, error), with Gouraud interpolation of the field, a z-buffer, Lambert
//! shading from a head light, and a colour bar per panel. Several panels (true | predicted |
//! error) go side by side in one PNG.
//!
//! Pixels are rasterised here (a z-buffered triangle fill is a few dozen lines and no plotting
//! crate draws shaded 3-D meshes); text, colour bars and PNG encoding are `plotters`'.
//!
//! ```no_run
//! use defgrasp_render::{Panel, View, render_panels};
//! let vertices = vec![[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]];
//! let faces = vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]];
//! let panel = Panel::new("stress (kPa)", &vertices, &faces, vec![0.0, 1.0, 2.0, 3.0]);
//! render_panels("tet.png".as_ref(), "one tet", &[panel], &View::default()).unwrap();
//! ```
//!
//! It does not draw volumes, cut planes or anything ParaView does: export VTU for that.

use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("writing '{path}': {cause}")]
    Write { path: String, cause: String },
    #[error("panel '{title}': {what}")]
    Input { title: String, what: String },
}

/// One picture of a field on a surface.
#[derive(Debug, Clone)]
pub struct Panel {
    pub title: String,
    /// Vertex positions (m); deformed positions if the panel shows the deformed shape.
    pub vertices: Vec<[f64; 3]>,
    /// Boundary triangles, outward (counter-clockwise from outside).
    pub faces: Vec<[u32; 3]>,
    /// Field value per vertex, in the unit the title names.
    pub values: Vec<f64>,
    /// Colour range; `None` = min..max of `values`.
    pub range: Option<(f64, f64)>,
}

impl Panel {
    pub fn new(title: &str, vertices: &[[f64; 3]], faces: &[[u32; 3]], values: Vec<f64>) -> Self {
        Panel {
            title: title.into(),
            vertices: vertices.to_vec(),
            faces: faces.to_vec(),
            values,
            range: None,
        }
    }

    pub fn with_range(mut self, lo: f64, hi: f64) -> Self {
        self.range = Some((lo, hi));
        self
    }

    fn value_range(&self) -> (f64, f64) {
        let (lo, hi) = self.range.unwrap_or_else(|| {
            let finite = self.values.iter().copied().filter(|v| v.is_finite());
            let lo = finite.clone().fold(f64::INFINITY, f64::min);
            let hi = finite.fold(f64::NEG_INFINITY, f64::max);
            if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) }
        });
        if hi > lo {
            (lo, hi)
        } else {
            (lo, lo + 1e-12_f64.max(lo.abs() * 1e-9))
        }
    }
}

/// Where the camera looks from (orthographic projection).
#[derive(Debug, Clone, Copy)]
pub struct View {
    /// Direction from the object towards the camera.
    pub eye: [f64; 3],
    /// Which way is up on the picture.
    pub up: [f64; 3],
    /// Pixel size of each panel's picture area.
    pub size: (u32, u32),
}

impl Default for View {
    fn default() -> Self {
        View {
            eye: [1.0, -1.3, 0.9],
            up: [0.0, 0.0, 1.0],
            size: (360, 360),
        }
    }
}

impl View {
    /// Rows: screen x, screen y (up), towards the camera.
    fn basis(&self) -> Matrix3<f64> {
        let w = Vector3::from(self.eye).normalize();
        let mut up = Vector3::from(self.up);
        if up.cross(&w).norm() < 1e-9 {
            up = if w.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            };
        }
        let u = up.cross(&w).normalize();
        let v = w.cross(&u);
        Matrix3::from_rows(&[u.transpose(), v.transpose(), w.transpose()])
    }
}

/// An RGB image with a coverage mask, as the rasteriser fills it.
#[derive(Debug, Clone)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    /// `None` where no triangle covers the pixel.
    pub pixels: Vec<Option<[u8; 3]>>,
}

/// Rasterises one panel's surface into an image of `view.size`, framing every panel with the same
/// `extent` (half-size in metres of the square the camera sees) so panels compare.
pub fn rasterise(
    panel: &Panel,
    view: &View,
    center: Vector3<f64>,
    extent: f64,
) -> Result<Image, RenderError> {
    let bad = |what: String| RenderError::Input {
        title: panel.title.clone(),
        what,
    };
    if panel.values.len() != panel.vertices.len() {
        return Err(bad(format!(
            "{} values for {} vertices",
            panel.values.len(),
            panel.vertices.len()
        )));
    }
    let n = panel.vertices.len() as u32;
    if let Some(f) = panel.faces.iter().find(|f| f.iter().any(|&i| i >= n)) {
        return Err(bad(format!("face {f:?} indexes past the {n} vertices")));
    }
    let (w, h) = view.size;
    let basis = view.basis();
    let scale = (w.min(h) as f64) * 0.46 / extent.max(1e-12);
    // screen coordinates: x right, y down, z towards the camera
    let screen: Vec<Vector3<f64>> = panel
        .vertices
        .iter()
        .map(|p| {
            let q = basis * (Vector3::from(*p) - center);
            Vector3::new(
                w as f64 / 2.0 + q.x * scale,
                h as f64 / 2.0 - q.y * scale,
                q.z,
            )
        })
        .collect();
    let (lo, hi) = panel.value_range();
    let light = Vector3::new(0.3, 0.4, 1.0).normalize();
    let mut depth = vec![f64::NEG_INFINITY; (w * h) as usize];
    let mut pixels = vec![None; (w * h) as usize];
    for f in &panel.faces {
        let [a, b, c] = f.map(|i| screen[i as usize]);
        // outward normal in view space: back faces (pointing away) are hidden by the z-buffer anyway,
        // but skipping them halves the work
        let area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
        if area >= 0.0 {
            continue; // clockwise on screen with y down = facing away
        }
        let n3 = {
            let pa = Vector3::from(panel.vertices[f[0] as usize]);
            let pb = Vector3::from(panel.vertices[f[1] as usize]);
            let pc = Vector3::from(panel.vertices[f[2] as usize]);
            basis * (pb - pa).cross(&(pc - pa))
        };
        let shade = 0.35 + 0.65 * (n3.normalize().dot(&light)).abs();
        let vals = f.map(|i| panel.values[i as usize]);
        let x0 = a.x.min(b.x).min(c.x).floor().max(0.0) as i64;
        let x1 = a.x.max(b.x).max(c.x).ceil().min(w as f64 - 1.0) as i64;
        let y0 = a.y.min(b.y).min(c.y).floor().max(0.0) as i64;
        let y1 = a.y.max(b.y).max(c.y).ceil().min(h as f64 - 1.0) as i64;
        for y in y0..=y1 {
            for x in x0..=x1 {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                let w0 = ((b.x - px) * (c.y - py) - (b.y - py) * (c.x - px)) / area;
                let w1 = ((c.x - px) * (a.y - py) - (c.y - py) * (a.x - px)) / area;
                let w2 = 1.0 - w0 - w1;
                if w0 < -1e-9 || w1 < -1e-9 || w2 < -1e-9 {
                    continue;
                }
                let z = w0 * a.z + w1 * b.z + w2 * c.z;
                let k = (y as u32 * w + x as u32) as usize;
                if z <= depth[k] {
                    continue;
                }
                depth[k] = z;
                let v = w0 * vals[0] + w1 * vals[1] + w2 * vals[2];
                let t = if v.is_finite() {
                    ((v - lo) / (hi - lo)).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let RGBColor(r, g, bl) = ViridisRGB.get_color(t as f32);
                let s = |ch: u8| (ch as f64 * shade).round().clamp(0.0, 255.0) as u8;
                pixels[k] = Some([s(r), s(g), s(bl)]);
            }
        }
    }
    Ok(Image {
        width: w,
        height: h,
        pixels,
    })
}

/// Renders panels side by side, each with its title and colour bar, into one PNG.
pub fn render_panels(
    path: &Path,
    title: &str,
    panels: &[Panel],
    view: &View,
) -> Result<(), RenderError> {
    let werr = |e: String| RenderError::Write {
        path: path.display().to_string(),
        cause: e,
    };
    // common framing: bounding box of every panel's vertices
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for p in panels {
        for v in &p.vertices {
            lo = lo.inf(&Vector3::from(*v));
            hi = hi.sup(&Vector3::from(*v));
        }
    }
    if !lo.x.is_finite() {
        lo = Vector3::zeros();
        hi = Vector3::zeros();
    }
    let center = (lo + hi) / 2.0;
    let extent = ((hi - lo).norm() / 2.0).max(1e-6);
    let images: Vec<Image> = panels
        .iter()
        .map(|p| rasterise(p, view, center, extent))
        .collect::<Result<_, _>>()?;

    let (pw, ph) = view.size;
    let bar_w = 70u32;
    let (header, footer) = (34u32, 8u32);
    let total_w = (pw + bar_w) * panels.len().max(1) as u32;
    let total_h = header + 22 + ph + footer;
    // drawn into a hidden temporary file beside the target, renamed over it when complete
    let draw = |path: &Path| -> Result<(), RenderError> {
        let root = BitMapBackend::new(path, (total_w, total_h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| werr(e.to_string()))?;
        root.draw(&Text::new(
            title.to_string(),
            (10, 8),
            ("sans-serif", 20).into_font(),
        ))
        .map_err(|e| werr(e.to_string()))?;
        for (i, (panel, img)) in panels.iter().zip(&images).enumerate() {
            let x0 = i as i32 * (pw + bar_w) as i32;
            let y0 = (header + 22) as i32;
            root.draw(&Text::new(
                panel.title.clone(),
                (x0 + 10, header as i32),
                ("sans-serif", 16).into_font(),
            ))
            .map_err(|e| werr(e.to_string()))?;
            for y in 0..img.height {
                for x in 0..img.width {
                    if let Some([r, g, b]) = img.pixels[(y * img.width + x) as usize] {
                        root.draw_pixel((x0 + x as i32, y0 + y as i32), &RGBColor(r, g, b))
                            .map_err(|e| werr(e.to_string()))?;
                    }
                }
            }
            // colour bar
            let (vlo, vhi) = panel.value_range();
            let bx = x0 + pw as i32 + 8;
            let (by0, by1) = (y0 + 10, y0 + ph as i32 - 10);
            for y in by0..=by1 {
                let t = 1.0 - (y - by0) as f64 / (by1 - by0) as f64;
                let c = ViridisRGB.get_color(t as f32);
                root.draw(&Rectangle::new([(bx, y), (bx + 14, y + 1)], c.filled()))
                    .map_err(|e| werr(e.to_string()))?;
            }
            for (t, y) in [(1.0, by0), (0.5, (by0 + by1) / 2), (0.0, by1)] {
                let v = vlo + t * (vhi - vlo);
                root.draw(&Text::new(
                    format_value(v),
                    (bx + 18, y - 6),
                    ("sans-serif", 12).into_font(),
                ))
                .map_err(|e| werr(e.to_string()))?;
            }
        }
        root.present().map_err(|e| werr(e.to_string()))?;
        Ok(())
    };
    defgrasp_core::atomic::write_atomically(path, draw, |e| werr(e.to_string()))
}

fn format_value(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-2..1e4).contains(&a) {
        format!("{v:.2e}")
    } else {
        format!("{v:.3}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unit cube's surface, outward.
    fn cube() -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        let v: Vec<[f64; 3]> = (0..8)
            .map(|i| {
                [
                    (i & 1) as f64 - 0.5,
                    ((i >> 1) & 1) as f64 - 0.5,
                    ((i >> 2) & 1) as f64 - 0.5,
                ]
            })
            .collect();
        let quads = [
            [0, 2, 3, 1],
            [4, 5, 7, 6],
            [0, 1, 5, 4],
            [2, 6, 7, 3],
            [0, 4, 6, 2],
            [1, 3, 7, 5],
        ];
        let f = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        (v, f)
    }

    #[test]
    fn cube_covers_the_middle_and_colours_follow_the_field() {
        let (v, f) = cube();
        let values: Vec<f64> = v.iter().map(|p| p[2] + 0.5).collect(); // 0 at the bottom, 1 at the top
        let panel = Panel::new("z", &v, &f, values).with_range(0.0, 1.0);
        let view = View {
            size: (100, 100),
            ..View::default()
        };
        let img = rasterise(&panel, &view, Vector3::zeros(), 0.9).unwrap();
        let at = |x: u32, y: u32| img.pixels[(y * img.width + x) as usize];
        assert!(at(50, 50).is_some(), "the centre is covered");
        assert!(
            at(0, 0).is_none() && at(99, 99).is_none(),
            "corners are background"
        );
        let covered = img.pixels.iter().filter(|p| p.is_some()).count();
        assert!(covered > 2000 && covered < 9000, "{covered}");
        // top of the picture shows the top face (high values: viridis yellow has more red+green than
        // the dark purple of the bottom)
        let col = |y: u32| (0..100).find_map(|x| at(x, y)).unwrap();
        let top = (20..80)
            .find_map(|y| (0..100).find_map(|x| at(x, y)).map(|_| y))
            .unwrap();
        let bottom = (20..90)
            .rev()
            .find(|&y| (0..100).any(|x| at(x, y).is_some()))
            .unwrap();
        let (t, b) = (col(top + 2), col(bottom - 2));
        assert!(
            t[0] as u32 + t[1] as u32 > b[0] as u32 + b[1] as u32,
            "{t:?} vs {b:?}"
        );
    }

    #[test]
    fn writes_a_png_with_several_panels() {
        let (v, f) = cube();
        let a = Panel::new("true", &v, &f, vec![1.0; 8]);
        let b = Panel::new("predicted", &v, &f, (0..8).map(|i| i as f64).collect());
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("fields.png");
        render_panels(&p, "cube", &[a, b], &View::default()).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        assert!(bytes.len() > 2000);
    }

    #[test]
    fn mismatched_values_are_an_error() {
        let (v, f) = cube();
        let e = rasterise(
            &Panel::new("x", &v, &f, vec![0.0; 3]),
            &View::default(),
            Vector3::zeros(),
            1.0,
        )
        .unwrap_err();
        assert!(e.to_string().contains("3 values for 8 vertices"), "{e}");
    }
}
