//! PNG charts for reports: lines (loss curves), scatter (predicted vs true), box plots
//! (refinement groups), grouped bars (per-object scores) and grasps drawn on their object
//! (contact pairs on the object's outline), all drawn with `plotters` on its bitmap backend
//! (text through the system fontconfig).
//!
//! Every function writes one PNG of [`SIZE`] pixels, creating the parent directory; non-finite
//! values are left out of the drawing rather than failing it.
//!
//! ```no_run
//! use defgrasp_eval::plot;
//! let loss = vec![(1.0, 0.9), (2.0, 0.5), (3.0, 0.3)];
//! plot::line_plot("out/loss.png", "training loss", "epoch", "MSE", &[("train", loss)]).unwrap();
//! plot::box_plot("out/q.png", "ground-truth Q", &[("all", vec![1.0, 2.0, 3.0]), ("low", vec![0.5, 0.7, 0.9])]).unwrap();
//! ```

use std::error::Error;
use std::path::Path;

use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::prelude::*;

/// Image size, pixels.
pub const SIZE: (u32, u32) = (960, 640);

/// A chart that could not be drawn or written.
#[derive(Debug, thiserror::Error)]
#[error("plotting '{path}': {cause}")]
pub struct PlotError {
    pub path: String,
    pub cause: String,
}

type DrawResult = Result<(), Box<dyn Error>>;

fn run(path: &Path, draw: impl FnOnce(&Path) -> DrawResult) -> Result<(), PlotError> {
    let err = |cause: String| PlotError {
        path: path.display().to_string(),
        cause,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
    }
    // drawn into a hidden temporary file beside the target, renamed over it when complete
    defgrasp_core::atomic::write_atomically(
        path,
        |p| draw(p).map_err(|e| err(e.to_string())),
        |e| err(e.to_string()),
    )
}

/// Finite (min, max) of the values, padded by 5 % (a unit span around a single value);
/// (0, 1) when there is no finite value.
fn padded_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if lo > hi {
        return (0.0, 1.0);
    }
    let pad = if hi > lo {
        0.05 * (hi - lo)
    } else {
        0.5 * lo.abs().max(1e-12)
    };
    (lo - pad, hi + pad)
}

fn color(i: usize) -> RGBColor {
    // Tableau-like, distinguishable in print
    const C: [(u8, u8, u8); 8] = [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
    ];
    let (r, g, b) = C[i % C.len()];
    RGBColor(r, g, b)
}

fn finite(points: &[(f64, f64)]) -> impl Iterator<Item = (f64, f64)> + '_ {
    points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
}

/// The chart's legend of its labelled series at `position`, on a translucent white box.
fn legend<'a, DB, CT>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> DrawResult
where
    DB: DrawingBackend + 'a,
    DB::ErrorType: 'static,
    CT: CoordTranslate,
{
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    Ok(())
}

/// Line series with at most this many points get a marker on each.
const MARKED_POINTS: usize = 60;

fn lines_on<Y>(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(&str, Vec<(f64, f64)>)],
    y: Y,
) -> DrawResult
where
    Y: AsRangedCoord<Value = f64>,
    Y::CoordDescType: ValueFormatter<f64>,
{
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let (x0, x1) = padded_range(series.iter().flat_map(|s| s.1.iter().map(|p| p.0)));
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(80)
        .build_cartesian_2d(x0..x1, y)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .draw()?;
    for (i, (name, pts)) in series.iter().enumerate() {
        let c = color(i);
        chart
            .draw_series(LineSeries::new(finite(pts), c.stroke_width(2)))?
            .label(*name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        // markers where points are few (one per epoch), so a single point shows too
        if pts.len() <= MARKED_POINTS {
            chart.draw_series(finite(pts).map(|p| Circle::new(p, 3, c.filled())))?;
        }
    }
    if series.len() > 1 || series.iter().any(|s| !s.0.is_empty()) {
        legend(&mut chart, SeriesLabelPosition::MiddleRight)?;
    }
    root.present()?;
    Ok(())
}

/// Line chart of one or more named series of (x, y) points.
pub fn line_plot(
    path: impl AsRef<Path>,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(&str, Vec<(f64, f64)>)],
) -> Result<(), PlotError> {
    run(path.as_ref(), |p| {
        let (y0, y1) = padded_range(series.iter().flat_map(|s| s.1.iter().map(|p| p.1)));
        lines_on(p, title, x_label, y_label, series, y0..y1)
    })
}

/// Line chart with a log₁₀ y axis (loss curves) spanning whole decades, so it always has
/// labelled ticks (a curve within one decade would otherwise get none); points with y ≤ 0 are
/// left out.
pub fn line_plot_log_y(
    path: impl AsRef<Path>,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(&str, Vec<(f64, f64)>)],
) -> Result<(), PlotError> {
    let positive: Vec<(&str, Vec<(f64, f64)>)> = series
        .iter()
        .map(|(n, pts)| (*n, pts.iter().copied().filter(|p| p.1 > 0.0).collect()))
        .collect();
    run(path.as_ref(), |p| {
        let ys = positive
            .iter()
            .flat_map(|s| s.1.iter().map(|p| p.1))
            .filter(|v| v.is_finite());
        let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
        let (lo, hi) = if lo <= hi {
            (
                10f64.powf((lo / 1.2).log10().floor()),
                10f64.powf((hi * 1.2).log10().ceil()),
            )
        } else {
            (0.1, 1.0)
        };
        lines_on(p, title, x_label, y_label, &positive, (lo..hi).log_scale())
    })
}

/// Scatter chart of named point series; `diagonal` adds the y = x line (predicted vs true).
pub fn scatter_plot(
    path: impl AsRef<Path>,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(&str, Vec<(f64, f64)>)],
    diagonal: bool,
) -> Result<(), PlotError> {
    run(path.as_ref(), |p| {
        let root = BitMapBackend::new(p, SIZE).into_drawing_area();
        root.fill(&WHITE)?;
        let xs = series
            .iter()
            .flat_map(|s| finite(&s.1).map(|p| p.0).collect::<Vec<_>>());
        let ys = series
            .iter()
            .flat_map(|s| finite(&s.1).map(|p| p.1).collect::<Vec<_>>());
        let ((mut x0, mut x1), (mut y0, mut y1)) = (padded_range(xs), padded_range(ys));
        if diagonal {
            // one square range, so the y = x line is the diagonal of the chart
            let (lo, hi) = (x0.min(y0), x1.max(y1));
            (x0, x1, y0, y1) = (lo, hi, lo, hi);
        }
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 24))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(80)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .draw()?;
        if diagonal {
            chart.draw_series(LineSeries::new(
                [(x0, x0), (x1, x1)],
                BLACK.mix(0.5).stroke_width(1),
            ))?;
        }
        for (i, (name, pts)) in series.iter().enumerate() {
            let c = color(i);
            chart
                .draw_series(finite(pts).map(|q| Circle::new(q, 2, c.mix(0.6).filled())))?
                .label(*name)
                .legend(move |(x, y)| Circle::new((x + 10, y), 4, c.filled()));
        }
        if !series.is_empty() {
            legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        }
        root.present()?;
        Ok(())
    })
}

/// The object's vertices (m) and named sets of grasps, each grasp its two contact points (m),
/// seen along the object's smallest principal axis (the plane of its two largest, so an
/// elongated object lies along x), in mm about the centroid: vertices as light grey dots, each
/// grasp as a line between its contacts with a dot at each end, in its set's colour. The first
/// set is drawn lightest (e.g. the starting grasps under the refined ones).
pub fn grasps_on_object(
    path: impl AsRef<Path>,
    title: &str,
    vertices: &[[f64; 3]],
    sets: &[(&str, Vec<[[f64; 3]; 2]>)],
) -> Result<(), PlotError> {
    use nalgebra::{Matrix3, SymmetricEigen, Vector3};
    let n = vertices.len().max(1) as f64;
    let c: Vector3<f64> = vertices
        .iter()
        .map(|v| Vector3::from(*v))
        .sum::<Vector3<f64>>()
        / n;
    let cov: Matrix3<f64> = vertices
        .iter()
        .map(|v| {
            let d = Vector3::from(*v) - c;
            d * d.transpose()
        })
        .sum::<Matrix3<f64>>()
        / n;
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let (ax, ay) = (
        eig.eigenvectors.column(order[0]).into_owned(),
        eig.eigenvectors.column(order[1]).into_owned(),
    );
    let proj = |v: &[f64; 3]| {
        let d = Vector3::from(*v) - c;
        (1e3 * d.dot(&ax), 1e3 * d.dot(&ay))
    };
    let obj: Vec<(f64, f64)> = vertices.iter().map(proj).collect();
    let lines: Vec<Vec<[(f64, f64); 2]>> = sets
        .iter()
        .map(|(_, g)| g.iter().map(|p| [proj(&p[0]), proj(&p[1])]).collect())
        .collect();
    run(path.as_ref(), |p| {
        let root = BitMapBackend::new(p, SIZE).into_drawing_area();
        root.fill(&WHITE)?;
        let all = obj
            .iter()
            .copied()
            .chain(lines.iter().flatten().flat_map(|l| l.iter().copied()));
        let pts: Vec<(f64, f64)> = all.filter(|q| q.0.is_finite() && q.1.is_finite()).collect();
        let (x0, x1) = padded_range(pts.iter().map(|q| q.0));
        let (y0, y1) = padded_range(pts.iter().map(|q| q.1));
        // equal scales on both axes
        let (w, h) = ((SIZE.0 - 96) as f64, (SIZE.1 - 104) as f64);
        let span = ((x1 - x0) / w).max((y1 - y0) / h);
        let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
        let (x0, x1, y0, y1) = (
            cx - 0.5 * span * w,
            cx + 0.5 * span * w,
            cy - 0.5 * span * h,
            cy + 0.5 * span * h,
        );
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 24))
            .margin(16)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        chart
            .configure_mesh()
            .x_desc("first principal axis (mm)")
            .y_desc("second (mm)")
            .draw()?;
        chart.draw_series(
            obj.iter()
                .map(|&q| Circle::new(q, 2, RGBColor(185, 185, 185).filled())),
        )?;
        for (i, ((name, _), ls)) in sets.iter().zip(&lines).enumerate() {
            let c = if i == 0 {
                RGBColor(150, 150, 150)
            } else {
                color(i - 1)
            };
            chart
                .draw_series(
                    ls.iter()
                        .map(|l| PathElement::new(l.to_vec(), c.stroke_width(2))),
                )?
                .label(*name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                });
            chart.draw_series(
                ls.iter()
                    .flat_map(|l| l.iter().copied())
                    .map(|q| Circle::new(q, 3, c.filled())),
            )?;
        }
        if !sets.is_empty() {
            legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        }
        root.present()?;
        Ok(())
    })
}

/// Box plot of named groups of values: box from the first to the third quartile with the
/// median (percentiles interpolated linearly, as numpy's default), whiskers to the most extreme
/// values within 1.5 IQR of the box, and the values beyond drawn as points (matplotlib's
/// convention). Empty groups draw nothing.
pub fn box_plot(
    path: impl AsRef<Path>,
    title: &str,
    groups: &[(&str, Vec<f64>)],
) -> Result<(), PlotError> {
    box_plot_labeled(path, title, "", groups)
}

/// Linear-interpolation percentile of sorted values (numpy's default), `q` in [0, 1].
fn percentile(sorted: &[f64], q: f64) -> f64 {
    let h = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// The five numbers a box shows and the outliers: (whisker low, q1, median, q3, whisker high).
fn box_stats(values: &[f64]) -> Option<([f64; 5], Vec<f64>)> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let (q1, med, q3) = (
        percentile(&v, 0.25),
        percentile(&v, 0.5),
        percentile(&v, 0.75),
    );
    let (lo_fence, hi_fence) = (q1 - 1.5 * (q3 - q1), q3 + 1.5 * (q3 - q1));
    let lo = v.iter().copied().find(|&x| x >= lo_fence).unwrap_or(q1);
    let hi = v
        .iter()
        .rev()
        .copied()
        .find(|&x| x <= hi_fence)
        .unwrap_or(q3);
    let outliers = v
        .iter()
        .copied()
        .filter(|&x| x < lo_fence || x > hi_fence)
        .collect();
    Some(([lo, q1, med, q3, hi], outliers))
}

type CategoryChart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// A chart whose x axis is `categories` at x = 0, 1, …, named under the axis (rotated when long).
fn category_chart<'a, 'b>(
    root: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    title: &str,
    y_label: &str,
    categories: &[&str],
    (y0, y1): (f64, f64),
) -> Result<CategoryChart<'a, 'b>, Box<dyn Error>> {
    let n = categories.len().max(1);
    let longest = categories
        .iter()
        .map(|c| c.chars().count())
        .max()
        .unwrap_or(1) as u32;
    let rotate = n > 6 || longest > 14;
    let label_area = if rotate {
        (longest * 7 + 20).min(260)
    } else {
        48
    };
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 24))
        .margin(16)
        .x_label_area_size(label_area)
        .y_label_area_size(80)
        .build_cartesian_2d(-0.5..n as f64 - 0.5, y0..y1)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(0)
        .y_desc(y_label)
        .draw()?;
    // names drawn by hand: plotters puts f64 ticks at round numbers only
    let size = if rotate { 13 } else { 14 };
    for (i, name) in categories.iter().enumerate() {
        let (px, py) = chart.backend_coord(&(i as f64, y0));
        let font = ("sans-serif", size).into_font();
        if rotate {
            let style = TextStyle::from(font.transform(FontTransform::Rotate90)).color(&BLACK);
            root.draw(&Text::new(name.to_string(), (px + size / 2, py + 6), style))?;
        } else {
            let w = (name.chars().count() as i32 * size) / 2;
            root.draw(&Text::new(
                name.to_string(),
                (px - w / 2, py + 8),
                TextStyle::from(font).color(&BLACK),
            ))?;
        }
    }
    Ok(chart)
}

/// [`box_plot`] with a y-axis description.
pub fn box_plot_labeled(
    path: impl AsRef<Path>,
    title: &str,
    y_label: &str,
    groups: &[(&str, Vec<f64>)],
) -> Result<(), PlotError> {
    run(path.as_ref(), |p| {
        let root = BitMapBackend::new(p, SIZE).into_drawing_area();
        root.fill(&WHITE)?;
        let names: Vec<&str> = groups.iter().map(|g| g.0).collect();
        let range = padded_range(groups.iter().flat_map(|g| g.1.iter().copied()));
        let mut chart = category_chart(&root, title, y_label, &names, range)?;
        for (i, (_, values)) in groups.iter().enumerate() {
            let Some(([lo, q1, med, q3, hi], outliers)) = box_stats(values) else {
                continue;
            };
            let (c, x) = (color(i), i as f64);
            let (w, cap) = (0.3, 0.12);
            let line = |pts: Vec<(f64, f64)>| PathElement::new(pts, c.stroke_width(2));
            chart.draw_series([Rectangle::new(
                [(x - w, q1), (x + w, q3)],
                c.mix(0.25).filled(),
            )])?;
            chart.draw_series([Rectangle::new(
                [(x - w, q1), (x + w, q3)],
                c.stroke_width(2),
            )])?;
            chart.draw_series([
                line(vec![(x - w, med), (x + w, med)]),
                line(vec![(x, q3), (x, hi)]),
                line(vec![(x, q1), (x, lo)]),
                line(vec![(x - cap, hi), (x + cap, hi)]),
                line(vec![(x - cap, lo), (x + cap, lo)]),
            ])?;
            chart.draw_series(
                outliers
                    .into_iter()
                    .map(|y| Circle::new((x, y), 3, c.stroke_width(1))),
            )?;
        }
        root.present()?;
        Ok(())
    })
}

/// Grouped bar chart: one cluster per category, one bar per series (`series[s].1[c]` is the
/// value of series s for category c; missing or non-finite values draw no bar).
pub fn bar_plot(
    path: impl AsRef<Path>,
    title: &str,
    y_label: &str,
    categories: &[&str],
    series: &[(&str, Vec<f64>)],
) -> Result<(), PlotError> {
    run(path.as_ref(), |p| {
        let root = BitMapBackend::new(p, SIZE).into_drawing_area();
        root.fill(&WHITE)?;
        let n = categories.len().max(1);
        let (y0, y1) = padded_range(series.iter().flat_map(|s| s.1.iter().copied()).chain([0.0]));
        // room above the bars for the legend
        let y1 = y1 + 0.15 * (y1 - y0);
        let mut chart = category_chart(&root, title, y_label, categories, (y0, y1))?;
        let width = 0.8 / series.len().max(1) as f64;
        for (s, (name, values)) in series.iter().enumerate() {
            let c = color(s);
            let bars = values
                .iter()
                .enumerate()
                .take(n)
                .filter(|(_, v)| v.is_finite())
                .map(|(i, &v)| {
                    let x = i as f64 - 0.4 + s as f64 * width;
                    Rectangle::new([(x, 0.0), (x + width * 0.95, v)], c.filled())
                });
            chart
                .draw_series(bars)?
                .label(*name)
                .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 12, y + 6)], c.filled()));
        }
        chart.draw_series(LineSeries::new(
            [(-0.5, 0.0), (n as f64 - 0.5, 0.0)],
            BLACK.stroke_width(1),
        ))?;
        if !series.is_empty() {
            legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        }
        root.present()?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn is_png(p: &Path) -> bool {
        std::fs::read(p)
            .map(|b| b.len() > 1000 && b.starts_with(b"\x89PNG"))
            .unwrap_or(false)
    }

    #[test]
    fn every_chart_kind_writes_a_png() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().join("nested");
        let curve: Vec<(f64, f64)> = (1..50).map(|i| (i as f64, 1.0 / i as f64)).collect();
        line_plot(
            d.join("line.png"),
            "loss",
            "epoch",
            "MSE",
            &[
                ("train", curve.clone()),
                ("val", vec![(1.0, f64::NAN), (2.0, 0.4)]),
            ],
        )
        .unwrap();
        line_plot_log_y(
            d.join("log.png"),
            "loss",
            "epoch",
            "MSE",
            &[("train", curve)],
        )
        .unwrap();
        let pts: Vec<(f64, f64)> = (0..500)
            .map(|i| (i as f64, i as f64 * 1.1 + (i % 7) as f64))
            .collect();
        scatter_plot(
            d.join("scatter.png"),
            "Q",
            "true",
            "predicted",
            &[("level", pts)],
            true,
        )
        .unwrap();
        box_plot(
            d.join("box.png"),
            "Q",
            &[
                ("all", vec![1.0, 2.0, 3.0, 4.0, 10.0]),
                ("low", vec![0.5, 0.7]),
                ("empty", vec![]),
            ],
        )
        .unwrap();
        bar_plot(
            d.join("bar.png"),
            "τ per object",
            "τ",
            &["cylinder-r0.020-h0.080", "b"],
            &[("τ_s", vec![0.5, -0.2]), ("τ_d", vec![0.3, f64::NAN])],
        )
        .unwrap();
        // an elongated box of vertices along z: its long axis is drawn along x
        let verts: Vec<[f64; 3]> = (0..200)
            .map(|i| {
                let t = i as f64 / 199.0;
                [0.01 * (7.0 * t).sin(), 0.005 * (3.0 * t).cos(), 0.08 * t]
            })
            .collect();
        let grasp = |z: f64| [[-0.01, 0.0, z], [0.01, 0.0, z]];
        grasps_on_object(
            d.join("grasps.png"),
            "grasps",
            &verts,
            &[
                ("start", vec![grasp(0.02)]),
                ("mode 0", vec![grasp(0.03), grasp(0.031)]),
                ("mode 1", vec![grasp(0.06)]),
            ],
        )
        .unwrap();
        for f in ["line", "log", "scatter", "box", "bar", "grasps"] {
            assert!(is_png(&d.join(format!("{f}.png"))), "{f}.png");
        }
        // box statistics as numpy / matplotlib compute them
        let (five, out) = box_stats(&[1.0, 2.0, 3.0, 4.0, 10.0]).unwrap();
        assert_eq!(five, [1.0, 2.0, 3.0, 4.0, 4.0]);
        assert_eq!(out, vec![10.0]);
        assert_eq!(percentile(&[1.0, 2.0, 3.0, 4.0], 0.25), 1.75);
        assert!(box_stats(&[f64::NAN]).is_none());
        // empty inputs still give a (blank) chart
        scatter_plot(d.join("empty.png"), "none", "x", "y", &[], false).unwrap();
        assert!(is_png(&d.join("empty.png")));
    }
}
