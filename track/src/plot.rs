//! The paper's plot: cumulative translation error on 0..1 m, one panel per weather pair, one curve
//! per method (failed pairs never reach the curve). Written as SVG and PNG (plotters; the PNG is
//! drawn into an RGB buffer and encoded with `image`). Text needs a TrueType font: DejaVu Sans
//! from the usual system folders, or `RELOCKIT_FONT`.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

use relockit_core::outputs::evaluation::ResultRow as PairResult;

use crate::{Result, TrackError};

const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Registers a system font once as "sans-serif".
fn font() -> Result<()> {
    static DONE: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    DONE.get_or_init(|| {
        let candidates: Vec<String> = std::env::var("RELOCKIT_FONT")
            .into_iter()
            .chain(FONT_PATHS.iter().map(|s| s.to_string()))
            .collect();
        let bytes = candidates
            .iter()
            .find_map(|p| std::fs::read(p).ok())
            .ok_or_else(|| {
                format!(
                    "no TrueType font for the plot labels (looked for {}): install fonts-dejavu-core or set RELOCKIT_FONT",
                    candidates.join(", ")
                )
            })?;
        let leaked: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, leaked)
            .map_err(|_| "the plot font is not a valid TrueType font".to_string())
    })
    .clone()
    .map_err(TrackError::Plot)
}

/// The colour of the `k`-th method (in name order) in the plots and the recording's series.
pub fn method_colour(k: usize) -> [u8; 3] {
    let c = colour(k);
    [c.0, c.1, c.2]
}

/// The `k`-th method's colour, for the plot and (through `method_colour`) the recording.
fn colour(k: usize) -> RGBColor {
    COLORS[k % COLORS.len()]
}

/// Ten distinguishable colours: `reproduce` compares nine methods (five trained runs among them),
/// and six colours had given features-gn and xfeat, features-contrastive and identity the same.
const COLORS: [RGBColor; 10] = [
    RGBColor(90, 90, 90),
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Cumulative curve points `(error, fraction <= error)` on 0..1 m.
pub fn curve(errors: &[f64]) -> Vec<(f64, f64)> {
    let n = errors.len().max(1) as f64;
    let mut e: Vec<f64> = errors.iter().copied().filter(|e| *e <= 1.0).collect();
    e.sort_by(f64::total_cmp);
    let mut pts = vec![(0.0, 0.0)];
    for (i, x) in e.iter().enumerate() {
        pts.push((*x, i as f64 / n));
        pts.push((*x, (i + 1) as f64 / n));
    }
    pts.push((1.0, e.len() as f64 / n));
    pts
}

fn draw<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    results: &BTreeMap<String, Vec<PairResult>>,
) -> Result<()> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| TrackError::Plot(x.to_string());
    area.fill(&WHITE).map_err(e)?;
    let mut weathers: Vec<String> = results
        .values()
        .flatten()
        .map(|r| r.weather_pair.clone())
        .collect();
    weathers.sort();
    weathers.dedup();
    let cols = weathers.len().clamp(1, 3);
    let rows = weathers.len().div_ceil(cols).max(1);
    let panels = area.split_evenly((rows, cols));
    for (panel, w) in panels.iter().zip(&weathers) {
        let mut chart = ChartBuilder::on(panel)
            .caption(w, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(32)
            .y_label_area_size(42)
            .build_cartesian_2d(0f64..1f64, 0f64..1f64)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("translation error [m]")
            .y_desc("fraction of pairs")
            .draw()
            .map_err(e)?;
        for (k, (name, rs)) in results.iter().enumerate() {
            let errs: Vec<f64> = rs
                .iter()
                .filter(|r| &r.weather_pair == w && !r.unreadable())
                .map(|r| r.translation_error_m)
                .collect();
            let color = colour(k);
            chart
                .draw_series(LineSeries::new(curve(&errs), color.stroke_width(2)))
                .map_err(e)?
                .label(name.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(e)?;
    }
    area.present().map_err(e)
}

/// Writes `<stem>.svg` and `<stem>.png`.
pub fn cumulative(results: &BTreeMap<String, Vec<PairResult>>, stem: &Path) -> Result<()> {
    font()?;
    let n = results
        .values()
        .flatten()
        .map(|r| r.weather_pair.as_str())
        .collect::<std::collections::BTreeSet<_>>()
        .len();
    let cols = n.clamp(1, 3) as u32;
    let rows = n.div_ceil(cols as usize).max(1) as u32;
    let size = (420 * cols, 340 * rows);
    let mut svg = String::new();
    {
        let area = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        draw(&area, results)?;
    }
    relockit_core::atomic::write_bytes(&stem.with_extension("svg"), svg.as_bytes())?;
    let mut buf = vec![0u8; (size.0 * size.1 * 3) as usize];
    {
        let area = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        draw(&area, results)?;
    }
    let img = image::RgbImage::from_raw(size.0, size.1, buf)
        .ok_or_else(|| TrackError::Plot("plot buffer size".into()))?;
    let png = relockit_core::image_io::encode_rgb_png(&img)?;
    Ok(relockit_core::atomic::write_bytes(
        &stem.with_extension("png"),
        &png,
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_curve_is_monotone_and_counts_failures_as_never_reached() {
        let c = curve(&[0.3, f64::INFINITY, 0.1, 2.0]);
        assert!(c.windows(2).all(|w| w[1].0 >= w[0].0 && w[1].1 >= w[0].1));
        assert_eq!(c.last().copied(), Some((1.0, 0.5)));
    }

    #[test]
    fn ten_methods_get_ten_different_colours() {
        let colours: std::collections::BTreeSet<[u8; 3]> = (0..10).map(method_colour).collect();
        assert_eq!(colours.len(), 10);
    }
}
