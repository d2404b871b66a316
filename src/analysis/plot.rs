//! SVG figures for the analysis report (docs/analysis.md, "Plots").
//!
//! The report step aggregates a finished sweep and writes these figures as `.svg` files under
//! `results/NAME/`; this module only turns plain data into SVG text, the caller writes the file.
//! Every figure is drawn by `plotters`' SVG backend (no hand-written SVG), ≈ 720×480 px, with a
//! title, axis labels (units are the caller's to supply), a legend and one colour per series.
//!
//! | function            | analogue in the paper (arXiv:2512.20605)                                 |
//! |---------------------|---------------------------------------------------------------------------|
//! | [`rate_distortion`] | Fig. 7: rate–distortion plane, one family per condition, frontier + points |
//! | [`bands`]           | Fig. 8 / A5: success vs episodes with IQR bands; Fig. 3/4: by-layer lines  |
//! | [`beta_traces`]     | Fig. 6: switching-unit β traces under the true subgoal boundaries         |
//! | [`panels`]          | Figs. 3–4 extended: metacontroller metrics by controlled layer, stacked   |
//!
//! Text is laid out with plotters' built-in size estimate (no font is loaded: the SVG names the
//! generic `sans-serif` family and the viewer picks the face), so the crate needs no system font
//! libraries. Bad input (no data, a non-finite number, mismatched lengths) is a [`PlotError`],
//! never a panic.

use plotters::coord::Shift;
use plotters::coord::ranged1d::{Ranged, ValueFormatter};
use plotters::coord::types::RangedCoordf64;
use plotters::element::DashedPathElement;
use plotters::prelude::*;

/// The SVG text of one figure, or why it could not be drawn.
pub type PlotResult = Result<String, PlotError>;

/// Why a figure could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// Nothing to draw: no series, or a series without data.
    #[error("nothing to plot: {0}")]
    Empty(String),
    /// A NaN or infinity in the data.
    #[error("{0} contains a non-finite value")]
    NonFinite(String),
    /// Data that cannot be drawn as asked (mismatched lengths, negative x on a log axis, …).
    #[error("invalid plot data: {0}")]
    Invalid(String),
    /// plotters failed to draw (its error as text).
    #[error("drawing failed: {0}")]
    Draw(String),
}

impl<E: std::error::Error + Send + Sync> From<DrawingAreaErrorKind<E>> for PlotError {
    fn from(e: DrawingAreaErrorKind<E>) -> Self {
        PlotError::Draw(e.to_string())
    }
}

/// One condition's family in the rate–distortion plane (Fig. 7).
#[derive(Debug, Clone, PartialEq)]
pub struct RdFamily {
    /// Legend entry, e.g. "frozen", "co-trained", "forced", "CompILE".
    pub name: String,
    /// The measured (distortion, rate) points, one per run or α.
    pub points: Vec<RdPoint>,
    /// Frontier knots, x increasing; drawn as a line, extended flat to the right edge.
    pub frontier: Vec<(f64, f64)>,
}

/// One point of a [`RdFamily`].
#[derive(Debug, Clone, PartialEq)]
pub struct RdPoint {
    pub x: f64,
    pub y: f64,
    /// Subgoal-aligned switching: drawn as a star (legend entry "subgoal-aligned") instead of a
    /// dot.
    pub aligned: bool,
    /// Drawn small next to the point, e.g. "α=0.17".
    pub label: Option<String>,
}

/// One series of [`bands`]: a median line over a translucent 25th–75th percentile band.
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    pub name: String,
    pub x: Vec<f64>,
    pub median: Vec<f64>,
    /// 25th percentile.
    pub lo: Vec<f64>,
    /// 75th percentile.
    pub hi: Vec<f64>,
}

/// One panel of [`beta_traces`].
#[derive(Debug, Clone, PartialEq)]
pub struct Trace {
    pub title: String,
    /// β_t for t = 0, 1, …; each in [0, 1].
    pub beta: Vec<f64>,
    /// Steps where the true subgoal changes: drawn as vertical dashed lines.
    pub boundaries: Vec<usize>,
    /// Switching threshold (0.5), drawn as a faint horizontal line.
    pub threshold: f64,
}

// ---------------------------------------------------------------------------------------------
// Style shared by all figures.

const WIDTH: u32 = 720;
const HEIGHT: u32 = 480;
const FONT: &str = "sans-serif";
const TITLE_SIZE: f64 = 24.0;
const PANEL_TITLE_SIZE: f64 = 17.0;
const AXIS_DESC_SIZE: f64 = 17.0;
const TICK_SIZE: f64 = 14.0;
const LEGEND_SIZE: f64 = 15.0;
const POINT_LABEL_SIZE: f64 = 12.0;
/// Height of one β panel; the figure grows with the number of traces.
const PANEL_HEIGHT: u32 = 170;
/// Width of the column right of the β panels that holds the legend.
const LEGEND_COLUMN: u32 = 170;

/// Series colours (Tableau 10 without its grey, which is kept for reference lines).
const PALETTE: [RGBColor; 9] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];
/// Reference lines (chance level, threshold), marker outlines and the neutral legend star.
const DIM: RGBColor = RGBColor(90, 90, 90);
const INK: RGBColor = RGBColor(30, 30, 30);
/// Subgoal boundaries in [`beta_traces`].
const BOUNDARY: RGBColor = RGBColor(214, 39, 40);

fn colour(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

type Area<'b> = DrawingArea<SVGBackend<'b>, Shift>;
type Chart<'a, 'b, X, Y> = ChartContext<'a, SVGBackend<'b>, Cartesian2d<X, Y>>;

/// A numeric axis of either scale: what the shared chart code needs from it.
trait Axis: Ranged<ValueType = f64> + ValueFormatter<f64> {}
impl<T: Ranged<ValueType = f64> + ValueFormatter<f64>> Axis for T {}

fn linear(lo: f64, hi: f64) -> RangedCoordf64 {
    (lo..hi).into()
}

fn log(lo: f64, hi: f64) -> LogCoord<f64> {
    (lo..hi).log_scale().into()
}

// ---------------------------------------------------------------------------------------------
// Shared chart setup.

/// Draws into a fresh white `width`×`height` SVG and returns its text.
fn render(
    (width, height): (u32, u32),
    draw: impl FnOnce(&Area<'_>) -> Result<(), PlotError>,
) -> PlotResult {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
        root.fill(&WHITE)?;
        draw(&root)?;
        root.present()?;
    }
    Ok(svg)
}

/// Caption (text, font size) and axis labels of a chart; `x` is `None` for stacked panels that
/// leave it to the bottom one.
struct Labels<'t> {
    caption: Option<(&'t str, f64)>,
    x: Option<&'t str>,
    y: &'t str,
    /// Right margin in pixels (room for the last x tick label).
    right: u32,
}

/// Where [`legend`] goes.
enum Place {
    /// Inside the plot, in the corner covering the least data.
    Corner,
    /// There.
    At(SeriesLabelPosition),
}

/// Chart with caption, axes, mesh, axis descriptions and tick labels: the setup every figure
/// shares.
fn axes<'a, 'b, X: Axis, Y: Axis>(
    area: &'a Area<'b>,
    labels: &Labels<'_>,
    x: X,
    y: Y,
) -> Result<Chart<'a, 'b, X, Y>, PlotError> {
    let mut builder = ChartBuilder::on(area);
    builder
        .margin(10)
        .margin_right(labels.right)
        .x_label_area_size(if labels.x.is_some() { 48 } else { 26 })
        .y_label_area_size(66);
    if let Some((caption, size)) = labels.caption {
        builder.caption(caption, (FONT, size));
    }
    let mut chart = builder.build_cartesian_2d(x, y)?;
    let mut mesh = chart.configure_mesh();
    mesh.y_desc(labels.y)
        .x_label_formatter(&tick)
        .y_label_formatter(&tick)
        .x_labels(8)
        .y_labels(8)
        .max_light_lines(4)
        .label_style((FONT, TICK_SIZE))
        .axis_desc_style((FONT, AXIS_DESC_SIZE))
        .bold_line_style(BLACK.mix(0.12))
        .light_line_style(BLACK.mix(0.04));
    if let Some(x) = labels.x {
        mesh.x_desc(x);
    }
    mesh.draw()?;
    Ok(chart)
}

/// Draws the legend of the labelled series at `place`.
fn legend<'a, 'b: 'a, X: Axis, Y: Axis>(
    chart: &mut Chart<'a, 'b, X, Y>,
    lines: &[Vec<(f64, f64)>],
    entries: &[&str],
    place: Place,
) -> Result<(), PlotError> {
    let position = match place {
        Place::At(position) => position,
        Place::Corner => emptiest_corner(chart, lines, entries),
    };
    chart
        .configure_series_labels()
        .position(position)
        .label_font((FONT, LEGEND_SIZE))
        .legend_area_size(30)
        .margin(10)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.5))
        .draw()?;
    Ok(())
}

/// The plot corner where a legend of `entries` covers the fewest pixels of `lines` (chart
/// coordinates; a single point is a marker, longer lines are sampled along their segments).
/// Ties go to the upper right, then upper left, lower right, lower left.
fn emptiest_corner<X: Axis, Y: Axis>(
    chart: &Chart<'_, '_, X, Y>,
    lines: &[Vec<(f64, f64)>],
    entries: &[&str],
) -> SeriesLabelPosition {
    let (xr, yr) = chart.plotting_area().get_pixel_range();
    // The legend box as plotters sizes it: its text estimate is ≈ 0.46 × font size per byte.
    let bytes = entries.iter().map(|e| e.len()).max().unwrap_or(0) as f64;
    let w = (bytes * 0.46 * LEGEND_SIZE + 30.0 + 20.0) as i32;
    let h = (entries.len() as f64 * LEGEND_SIZE * 1.05 + 20.0) as i32;
    let mut pixels: Vec<(i32, i32)> = Vec::new();
    for line in lines {
        let px: Vec<(i32, i32)> = line.iter().map(|p| chart.backend_coord(p)).collect();
        if let [p] = px[..] {
            pixels.push(p);
        }
        for s in px.windows(2) {
            pixels.extend((0..=16).map(|k| {
                let t = f64::from(k) / 16.0;
                (
                    s[0].0 + (f64::from(s[1].0 - s[0].0) * t) as i32,
                    s[0].1 + (f64::from(s[1].1 - s[0].1) * t) as i32,
                )
            }));
        }
    }
    let covered = |(x0, y0): (i32, i32)| {
        let (x1, y1) = (x0 + w, y0 + h);
        pixels
            .iter()
            .filter(|&&(x, y)| x >= x0 - 6 && x <= x1 + 6 && y >= y0 - 6 && y <= y1 + 6)
            .count()
    };
    let (left, right) = (xr.start + 5, xr.end - 5 - w);
    let (top, bottom) = (yr.start + 5, yr.end - 5 - h);
    [
        (SeriesLabelPosition::UpperRight, (right, top)),
        (SeriesLabelPosition::UpperLeft, (left, top)),
        (SeriesLabelPosition::LowerRight, (right, bottom)),
        (SeriesLabelPosition::LowerLeft, (left, bottom)),
    ]
    .into_iter()
    // `min_by_key` keeps the first of equal corners.
    .min_by_key(|&(_, corner)| covered(corner))
    .map_or(SeriesLabelPosition::UpperRight, |(position, _)| position)
}

/// Tick label: plain decimals in [0.01, 10⁵), otherwise short scientific notation ("1e-3").
fn tick(v: &f64) -> String {
    let v = *v;
    let a = v.abs();
    if a == 0.0 {
        return "0".into();
    }
    if !(1e-2..1e5).contains(&a) {
        let s = format!("{v:.2e}");
        let (mantissa, exp) = s.split_once('e').unwrap_or((&s, "0"));
        return format!("{}e{exp}", trim_zeros(mantissa));
    }
    trim_zeros(&format!("{v:.3}")).to_string()
}

fn trim_zeros(s: &str) -> &str {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.')
    } else {
        s
    }
}

// ---------------------------------------------------------------------------------------------
// Validation and ranges.

fn finite<'v>(what: &str, values: impl IntoIterator<Item = &'v f64>) -> Result<(), PlotError> {
    if values.into_iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(PlotError::NonFinite(what.to_string()))
    }
}

/// The smallest interval holding some values.
#[derive(Clone, Copy)]
struct Span {
    lo: f64,
    hi: f64,
}

impl Span {
    fn of(values: impl IntoIterator<Item = f64>) -> Option<Span> {
        values.into_iter().fold(None, |s, v| match s {
            None => Some(Span { lo: v, hi: v }),
            Some(Span { lo, hi }) => Some(Span {
                lo: lo.min(v),
                hi: hi.max(v),
            }),
        })
    }

    /// Widened by `frac` of its width on each side (a degenerate span by ±max(|v|/10, 1)).
    fn padded(self, frac: f64) -> Span {
        let width = self.hi - self.lo;
        let pad = if width > 0.0 {
            width * frac
        } else {
            (self.lo.abs() / 10.0).max(1.0)
        };
        Span {
            lo: self.lo - pad,
            hi: self.hi + pad,
        }
    }

    /// For a log axis (positive values): widened by 5% of its decades on each side, at least
    /// 0.1 decade.
    fn padded_log(self) -> Span {
        let decades = (self.hi / self.lo).log10();
        let pad = 10f64.powf((decades * 0.05).max(0.1));
        Span {
            lo: self.lo / pad,
            hi: self.hi * pad,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Fig. 7: rate–distortion plane.

/// The rate–distortion plane (the analogue of the paper's Fig. 7): for each family (condition:
/// frozen / co-trained / forced / CompILE) its measured points as dots, subgoal-aligned ones as
/// stars (one legend entry "subgoal-aligned" for all families), optional point labels, and its
/// frontier as a line through the knots, extended flat to the right edge of the plot.
///
/// With `log_y` the y axis is logarithmic (rates span 1e-3..1e3); it spans the positive y
/// values, and points or knots with `y <= 0` are clamped to the bottom of the axis.
///
/// Errors: no family, a family with neither points nor frontier, a non-finite coordinate, or
/// frontier knots whose x decreases.
pub fn rate_distortion(
    title: &str,
    x_label: &str,
    y_label: &str,
    families: &[RdFamily],
    log_y: bool,
) -> PlotResult {
    if families.is_empty() {
        return Err(PlotError::Empty("rate_distortion: no family".into()));
    }
    for f in families {
        if f.points.is_empty() && f.frontier.is_empty() {
            return Err(PlotError::Empty(format!(
                "family {:?}: no points, no frontier",
                f.name
            )));
        }
        let what = format!("family {:?}", f.name);
        finite(&what, f.points.iter().flat_map(|p| [&p.x, &p.y]))?;
        finite(&what, f.frontier.iter().flat_map(|(x, y)| [x, y]))?;
        if f.frontier.windows(2).any(|k| k[1].0 < k[0].0) {
            return Err(PlotError::Invalid(format!(
                "family {:?}: frontier x decreases",
                f.name
            )));
        }
    }
    let coords = || {
        families.iter().flat_map(|f| {
            f.points
                .iter()
                .map(|p| (p.x, p.y))
                .chain(f.frontier.iter().copied())
        })
    };
    let xs = Span::of(coords().map(|c| c.0))
        .expect("families hold data")
        .padded(0.05);
    let labels = Labels {
        caption: Some((title, TITLE_SIZE)),
        x: Some(x_label),
        y: y_label,
        right: 28,
    };
    render((WIDTH, HEIGHT), |root| {
        if log_y {
            let ys = Span::of(coords().map(|c| c.1).filter(|&y| y > 0.0))
                .unwrap_or(Span { lo: 1e-3, hi: 1.0 })
                .padded_log();
            let mut chart = axes(root, &labels, linear(xs.lo, xs.hi), log(ys.lo, ys.hi))?;
            draw_rd(&mut chart, families, xs.hi, ys.lo)
        } else {
            let ys = Span::of(coords().map(|c| c.1))
                .expect("families hold data")
                .padded(0.05);
            let mut chart = axes(root, &labels, linear(xs.lo, xs.hi), linear(ys.lo, ys.hi))?;
            draw_rd(&mut chart, families, xs.hi, f64::NEG_INFINITY)
        }
    })
}

/// The families' series on a built chart; `right` is the x axis end (the frontier runs flat to
/// it), y values below `floor` are drawn at `floor`.
fn draw_rd<'a, 'b: 'a, X: Axis, Y: Axis>(
    chart: &mut Chart<'a, 'b, X, Y>,
    families: &[RdFamily],
    right: f64,
    floor: f64,
) -> Result<(), PlotError> {
    let at = |x: f64, y: f64| (x, y.max(floor));
    let mut lines = Vec::new();
    let mut names: Vec<&str> = Vec::new();
    for (i, f) in families.iter().enumerate() {
        let c = colour(i);
        if let Some(&(_, last)) = f.frontier.last() {
            let line: Vec<(f64, f64)> = f
                .frontier
                .iter()
                .map(|&(x, y)| at(x, y))
                .chain(std::iter::once(at(right, last)))
                .collect();
            lines.push(line.clone());
            chart.draw_series(LineSeries::new(line, c.stroke_width(2)))?;
        }
        lines.extend(f.points.iter().map(|p| vec![at(p.x, p.y)]));
        chart
            .draw_series(f.points.iter().filter(|p| !p.aligned).map(|p| {
                EmptyElement::at(at(p.x, p.y))
                    + Circle::new((0, 0), 5, c.filled())
                    + Circle::new((0, 0), 5, INK.mix(0.6))
            }))?
            .label(f.name.as_str())
            .legend(move |(x, y)| {
                EmptyElement::at((x, y))
                    + PathElement::new(vec![(0, 0), (22, 0)], c.stroke_width(2))
                    + Circle::new((11, 0), 5, c.filled())
            });
        names.push(&f.name);
    }
    let aligned: Vec<(RGBColor, (f64, f64))> = families
        .iter()
        .enumerate()
        .flat_map(|(i, f)| {
            f.points
                .iter()
                .filter(|p| p.aligned)
                .map(move |p| (colour(i), at(p.x, p.y)))
        })
        .collect();
    if !aligned.is_empty() {
        chart
            .draw_series(aligned.iter().map(|&(c, p)| {
                let s = star((0, 0), 9);
                EmptyElement::at(p)
                    + Polygon::new(s[..10].to_vec(), c.filled())
                    + PathElement::new(s, INK.stroke_width(1))
            }))?
            .label("subgoal-aligned")
            .legend(|(x, y)| {
                let s = star((11, 0), 9);
                EmptyElement::at((x, y))
                    + Polygon::new(s[..10].to_vec(), WHITE.filled())
                    + PathElement::new(s, INK.stroke_width(1))
            });
        names.push("subgoal-aligned");
    }
    let point_label = (FONT, POINT_LABEL_SIZE).into_font().color(&INK);
    chart.draw_series(families.iter().flat_map(|f| {
        f.points.iter().filter_map(|p| {
            let text = p.label.as_ref()?;
            Some(
                EmptyElement::at(at(p.x, p.y))
                    + Text::new(text.clone(), (8, -16), point_label.clone()),
            )
        })
    }))?;
    legend(chart, &lines, &names, Place::Corner)
}

/// Vertices of a five-pointed star of outer radius `r` around `centre` (pixels), closed (the
/// first vertex repeated last) so that the same list serves as fill and outline.
fn star(centre: (i32, i32), r: i32) -> Vec<(i32, i32)> {
    (0..=10)
        .map(|k| {
            let radius = if k % 2 == 0 {
                f64::from(r)
            } else {
                f64::from(r) * 0.42
            };
            let angle =
                -std::f64::consts::FRAC_PI_2 + f64::from(k % 10) * std::f64::consts::PI / 5.0;
            (
                centre.0 + (radius * angle.cos()).round() as i32,
                centre.1 + (radius * angle.sin()).round() as i32,
            )
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// Fig. 8 / A5 and Fig. 3/4: lines with IQR bands.

/// Median lines over translucent interquartile bands (the analogue of the paper's Fig. 8 / A5,
/// success vs episodes; with empty-width bands also the by-layer lines of Fig. 3/4), with an
/// optional dashed horizontal `reference` line such as `("chance", 0.25)`.
///
/// `log_x`: the x axis is logarithmic. x must then be non-negative; if any x is 0 (episode 0),
/// every series is drawn at x + 1 and the axis label says so (`"<x_label> + 1"`), so episode 0
/// sits at the left end of the axis, 1. Without a zero x is drawn as given.
///
/// `y_range`: the y axis span; data outside it is clamped to its edges. `None` fits the data
/// (and the reference line).
///
/// Errors: no series, a series without points, lengths of `x`/`median`/`lo`/`hi` differing,
/// a non-finite value, negative x with `log_x`, an empty or non-finite `y_range`.
pub fn bands(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Band],
    log_x: bool,
    y_range: Option<(f64, f64)>,
    reference: Option<(&str, f64)>,
) -> PlotResult {
    check_bands("bands", series, log_x)?;
    let ys = y_span(series, y_range, reference)?;
    let shift = if log_x && series.iter().any(|s| s.x.contains(&0.0)) {
        1.0
    } else {
        0.0
    };
    let x_label = if shift > 0.0 {
        format!("{x_label} + 1")
    } else {
        x_label.to_string()
    };
    let xs = Span::of(series.iter().flat_map(|s| s.x.iter().map(|x| x + shift)))
        .expect("series hold points");
    let labels = Labels {
        caption: Some((title, TITLE_SIZE)),
        x: Some(&x_label),
        y: y_label,
        right: 28,
    };
    render((WIDTH, HEIGHT), |root| {
        if log_x {
            let xs = if xs.hi > xs.lo { xs } else { xs.padded_log() };
            let mut chart = axes(root, &labels, log(xs.lo, xs.hi), linear(ys.lo, ys.hi))?;
            draw_bands(&mut chart, series, shift, ys, xs, reference)
        } else {
            let xs = if xs.hi > xs.lo { xs } else { xs.padded(0.05) };
            let mut chart = axes(root, &labels, linear(xs.lo, xs.hi), linear(ys.lo, ys.hi))?;
            draw_bands(&mut chart, series, shift, ys, xs, reference)
        }
    })
}

/// The errors [`bands`] and [`panels`] share: no series, a series without points, lengths of
/// `x`/`median`/`lo`/`hi` differing, a non-finite value, negative x with `log_x`.
fn check_bands(what: &str, series: &[Band], log_x: bool) -> Result<(), PlotError> {
    if series.is_empty() {
        return Err(PlotError::Empty(format!("{what}: no series")));
    }
    for s in series {
        let n = s.x.len();
        if n == 0 {
            return Err(PlotError::Empty(format!("series {:?}: no points", s.name)));
        }
        if s.median.len() != n || s.lo.len() != n || s.hi.len() != n {
            return Err(PlotError::Invalid(format!(
                "series {:?}: x, median, lo, hi have lengths {}, {}, {}, {}",
                s.name,
                n,
                s.median.len(),
                s.lo.len(),
                s.hi.len()
            )));
        }
        finite(
            &format!("series {:?}", s.name),
            s.x.iter().chain(&s.median).chain(&s.lo).chain(&s.hi),
        )?;
        if log_x && s.x.iter().any(|&x| x < 0.0) {
            return Err(PlotError::Invalid(format!(
                "series {:?}: negative x on a log axis",
                s.name
            )));
        }
    }
    Ok(())
}

/// The y span of checked `series`: `y_range` (an error when empty or non-finite), else the
/// data's and the reference line's, padded by 5%.
fn y_span(
    series: &[Band],
    y_range: Option<(f64, f64)>,
    reference: Option<(&str, f64)>,
) -> Result<Span, PlotError> {
    if let Some((name, r)) = reference {
        finite(&format!("reference {name:?}"), [&r])?;
    }
    match y_range {
        Some((lo, hi)) => {
            finite("y_range", [&lo, &hi])?;
            if lo >= hi {
                return Err(PlotError::Invalid(format!("y_range ({lo}, {hi}) is empty")));
            }
            Ok(Span { lo, hi })
        }
        None => Ok(Span::of(
            series
                .iter()
                .flat_map(|s| s.median.iter().chain(&s.lo).chain(&s.hi).copied())
                .chain(reference.map(|r| r.1)),
        )
        .expect("series hold points")
        .padded(0.05)),
    }
}

fn draw_bands<'a, 'b: 'a, X: Axis, Y: Axis>(
    chart: &mut Chart<'a, 'b, X, Y>,
    series: &[Band],
    shift: f64,
    ys: Span,
    xs: Span,
    reference: Option<(&str, f64)>,
) -> Result<(), PlotError> {
    let y = |v: f64| v.clamp(ys.lo, ys.hi);
    let mut lines = Vec::new();
    let mut names: Vec<&str> = Vec::new();
    for (i, s) in series.iter().enumerate() {
        let c = colour(i);
        let band: Vec<(f64, f64)> = (s.x.iter().zip(&s.lo))
            .chain(s.x.iter().zip(&s.hi).rev())
            .map(|(&x, &v)| (x + shift, y(v)))
            .collect();
        chart.draw_series(std::iter::once(Polygon::new(
            band.clone(),
            c.mix(0.2).filled(),
        )))?;
        let median: Vec<(f64, f64)> =
            s.x.iter()
                .zip(&s.median)
                .map(|(&x, &v)| (x + shift, y(v)))
                .collect();
        chart
            .draw_series(LineSeries::new(median.clone(), c.stroke_width(2)))?
            .label(s.name.as_str())
            .legend(move |(x, y)| {
                EmptyElement::at((x, y))
                    + Rectangle::new([(0, -6), (22, 6)], c.mix(0.2).filled())
                    + PathElement::new(vec![(0, 0), (22, 0)], c.stroke_width(2))
            });
        lines.push(band);
        lines.push(median);
        names.push(&s.name);
    }
    if let Some((name, r)) = reference {
        let line = vec![(xs.lo, y(r)), (xs.hi, y(r))];
        chart
            .draw_series(DashedLineSeries::new(
                line.clone(),
                8,
                5,
                DIM.stroke_width(2),
            ))?
            .label(name)
            .legend(|(x, y)| {
                DashedPathElement::new(vec![(x, y), (x + 22, y)], 6, 4, DIM.stroke_width(2))
            });
        lines.push(line);
        names.push(name);
    }
    legend(chart, &lines, &names, Place::Corner)
}

/// One panel of [`panels`]: a titled y axis with its series.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    pub title: String,
    pub y_label: String,
    pub series: Vec<Band>,
    /// The y axis span as in [`bands`]; `None` fits the data.
    pub y_range: Option<(f64, f64)>,
    /// A dashed horizontal line, e.g. `("chance", 0.25)`.
    pub reference: Option<(String, f64)>,
}

/// Height of one of [`panels`]' panels in pixels.
const BAND_PANEL_HEIGHT: u32 = 210;

/// Stacked panels of median lines over interquartile bands sharing one linear x axis (the
/// by-layer figure: one metric per panel, one series per condition, so a series keeps its
/// colour from panel to panel). The figure is 720 px wide and 210 px per panel (at least
/// 480 px); each panel has its own legend, the x axis label sits under the last.
///
/// Errors: no panel, and for any panel those of [`bands`] (without a log axis).
pub fn panels(title: &str, x_label: &str, panels: &[Panel]) -> PlotResult {
    if panels.is_empty() {
        return Err(PlotError::Empty("panels: no panel".into()));
    }
    let mut spans = Vec::with_capacity(panels.len());
    for p in panels {
        check_bands(&format!("panel {:?}", p.title), &p.series, false)?;
        let reference = p.reference.as_ref().map(|(n, v)| (n.as_str(), *v));
        spans.push(y_span(&p.series, p.y_range, reference)?);
    }
    let xs = Span::of(
        panels
            .iter()
            .flat_map(|p| p.series.iter().flat_map(|s| s.x.iter().copied())),
    )
    .expect("panels hold points");
    let xs = if xs.hi > xs.lo { xs } else { xs.padded(0.05) };
    let height = (BAND_PANEL_HEIGHT * panels.len() as u32 + 60).max(HEIGHT);
    render((WIDTH, height), |root| {
        let body = root.titled(title, (FONT, TITLE_SIZE))?;
        let areas = body.split_evenly((panels.len(), 1));
        for (i, ((p, ys), area)) in panels.iter().zip(&spans).zip(&areas).enumerate() {
            let labels = Labels {
                caption: Some((&p.title, PANEL_TITLE_SIZE)),
                x: (i + 1 == panels.len()).then_some(x_label),
                y: &p.y_label,
                right: 28,
            };
            let mut chart = axes(area, &labels, linear(xs.lo, xs.hi), linear(ys.lo, ys.hi))?;
            let reference = p.reference.as_ref().map(|(n, v)| (n.as_str(), *v));
            draw_bands(&mut chart, &p.series, 0.0, *ys, xs, reference)?;
        }
        Ok(())
    })
}

// ---------------------------------------------------------------------------------------------
// Fig. 6: β traces.

/// β traces of the switching unit under the ground-truth subgoal boundaries (the analogue of
/// the paper's Fig. 6): one panel per trace, stacked vertically, each with β_t (y in [0, 1])
/// against the time step, the boundaries as vertical dashed lines and the threshold as a faint
/// horizontal line. The figure is 720 px wide and grows by 170 px per trace (at least 480 px);
/// the legend sits beside the first panel, the x axis label under the last.
///
/// Errors: no trace, a trace without steps, a non-finite β or threshold, β or threshold outside
/// [0, 1], a boundary past the last step.
pub fn beta_traces(title: &str, traces: &[Trace]) -> PlotResult {
    if traces.is_empty() {
        return Err(PlotError::Empty("beta_traces: no trace".into()));
    }
    for t in traces {
        let what = format!("trace {:?}", t.title);
        if t.beta.is_empty() {
            return Err(PlotError::Empty(format!("{what}: no steps")));
        }
        finite(&what, t.beta.iter().chain([&t.threshold]))?;
        if t.beta
            .iter()
            .chain([&t.threshold])
            .any(|b| !(0.0..=1.0).contains(b))
        {
            return Err(PlotError::Invalid(format!(
                "{what}: β or threshold outside [0, 1]"
            )));
        }
        if let Some(b) = t.boundaries.iter().find(|&&b| b >= t.beta.len()) {
            return Err(PlotError::Invalid(format!(
                "{what}: boundary {b} past the last step {}",
                t.beta.len() - 1
            )));
        }
    }
    let n = traces.len() as u32;
    let height = (PANEL_HEIGHT * n + 60).max(HEIGHT);
    let threshold_name = match traces[0].threshold {
        t if traces.iter().all(|u| u.threshold == t) => format!("threshold {}", tick(&t)),
        _ => "threshold".to_string(),
    };
    render((WIDTH, height), |root| {
        let body = root.titled(title, (FONT, TITLE_SIZE))?;
        // Panels on the left; the legend beside the first one (plotters clips a chart's legend
        // to its plot, so it gets a chart of its own without axes).
        let (plots, side) = body.split_horizontally(WIDTH - LEGEND_COLUMN);
        let panels = plots.split_evenly((traces.len(), 1));
        for (i, (t, panel)) in traces.iter().zip(&panels).enumerate() {
            let last = i + 1 == traces.len();
            let labels = Labels {
                caption: Some((&t.title, PANEL_TITLE_SIZE)),
                x: last.then_some("time step t"),
                y: "β",
                right: 16,
            };
            let steps = (t.beta.len() - 1).max(1) as f64;
            let mut chart = axes(panel, &labels, linear(0.0, steps), linear(0.0, 1.0))?;
            draw_trace(&mut chart, t, steps, &threshold_name)?;
        }
        let key = &side.split_evenly((traces.len(), 1))[0];
        let mut chart = ChartBuilder::on(key)
            .margin_top(30)
            .build_cartesian_2d(linear(0.0, 1.0), linear(0.0, 1.0))?;
        let none = Trace {
            title: String::new(),
            beta: Vec::new(),
            boundaries: Vec::new(),
            threshold: 0.0,
        };
        draw_trace(&mut chart, &none, 0.0, &threshold_name)?;
        let names = [threshold_name.as_str(), "subgoal boundary", "β_t"];
        legend(
            &mut chart,
            &[],
            &names,
            Place::At(SeriesLabelPosition::UpperLeft),
        )
    })
}

/// One β panel's series, each labelled for the legend (with an empty `t`: only the labels).
fn draw_trace<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b, RangedCoordf64, RangedCoordf64>,
    t: &Trace,
    steps: f64,
    threshold_name: &str,
) -> Result<(), PlotError> {
    let threshold = (!t.beta.is_empty()).then_some([(0.0, t.threshold), (steps, t.threshold)]);
    chart
        .draw_series(LineSeries::new(
            threshold.into_iter().flatten(),
            DIM.mix(0.45),
        ))?
        .label(threshold_name)
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], DIM.mix(0.45)));
    chart
        .draw_series(t.boundaries.iter().map(|&b| {
            DashedPathElement::new(
                vec![(b as f64, 0.0), (b as f64, 1.0)],
                6,
                4,
                BOUNDARY.stroke_width(1),
            )
        }))?
        .label("subgoal boundary")
        .legend(|(x, y)| {
            DashedPathElement::new(vec![(x, y), (x + 22, y)], 6, 4, BOUNDARY.stroke_width(1))
        });
    let beta = t.beta.iter().enumerate().map(|(s, &b)| (s as f64, b));
    chart
        .draw_series(LineSeries::new(beta, colour(0).stroke_width(2)))?
        .label("β_t")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], colour(0).stroke_width(2)));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_labels_are_short() {
        assert_eq!(tick(&0.0), "0");
        assert_eq!(tick(&0.25), "0.25");
        assert_eq!(tick(&1.0), "1");
        assert_eq!(tick(&1500.0), "1500");
        assert_eq!(tick(&1e-3), "1e-3");
        assert_eq!(tick(&2.5e4), "25000");
        assert_eq!(tick(&2.5e5), "2.5e5");
        assert_eq!(tick(&-0.125), "-0.125");
    }

    #[test]
    fn log_padding_keeps_values_inside() {
        let s = Span { lo: 1e-3, hi: 1e3 }.padded_log();
        assert!(s.lo < 1e-3 && s.hi > 1e3);
        let s = Span { lo: 2.0, hi: 2.0 }.padded_log();
        assert!(s.lo < 2.0 && s.hi > 2.0);
    }
}
