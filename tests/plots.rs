//! The report's SVG figures (src/analysis/plot.rs): they parse, carry their labels as text, draw
//! one marker / band / line per datum, and reject bad input with an error instead of a panic.
//!
//! Set `TEMPO_PLOT_SAMPLES=DIR` to also write the sample figures to DIR for a look.

use std::collections::{BTreeMap, BTreeSet};

use tempo::analysis::plot::{
    Band, Panel, PlotError, RdFamily, RdPoint, Trace, bands, beta_traces, panels, rate_distortion,
};

// ---------------------------------------------------------------------------------------------
// What an SVG holds, read back with roxmltree.

#[derive(Debug)]
struct Shape {
    colour: String,
    points: Vec<(f64, f64)>,
}

#[derive(Debug, Default)]
struct Svg {
    width: f64,
    height: f64,
    texts: Vec<String>,
    /// Filled circles: (fill, (cx, cy)).
    dots: Vec<(String, (f64, f64))>,
    /// Filled polygons by fill colour.
    polygons: Vec<Shape>,
    /// Polylines by stroke colour.
    polylines: Vec<Shape>,
}

fn parse(svg: &str) -> Svg {
    let doc = roxmltree::Document::parse(svg).expect("the SVG parses as XML");
    let root = doc.root_element();
    assert_eq!(root.tag_name().name(), "svg");
    let num = |n: roxmltree::Node, a: &str| -> f64 {
        n.attribute(a)
            .unwrap_or_else(|| panic!("<{}> has {a}", n.tag_name().name()))
            .parse()
            .expect("a number")
    };
    let points = |n: roxmltree::Node| -> Vec<(f64, f64)> {
        n.attribute("points")
            .expect("points")
            .split_whitespace()
            .map(|p| {
                let (x, y) = p.split_once(',').expect("x,y");
                (x.parse().expect("x"), y.parse().expect("y"))
            })
            .collect()
    };
    let mut out = Svg {
        width: num(root, "width"),
        height: num(root, "height"),
        ..Svg::default()
    };
    for n in doc.descendants().filter(|n| n.is_element()) {
        let attr = |a: &str| n.attribute(a).unwrap_or("").to_string();
        match n.tag_name().name() {
            "text" => out.texts.push(n.text().unwrap_or("").trim().to_string()),
            "circle" if attr("fill") != "none" => {
                out.dots.push((attr("fill"), (num(n, "cx"), num(n, "cy"))))
            }
            "polygon" => out.polygons.push(Shape {
                colour: attr("fill"),
                points: points(n),
            }),
            "polyline" => out.polylines.push(Shape {
                colour: attr("stroke"),
                points: points(n),
            }),
            _ => {}
        }
    }
    out
}

impl Svg {
    fn has_text(&self, s: &str) -> bool {
        self.texts.iter().any(|t| t == s)
    }

    fn assert_texts(&self, wanted: &[&str]) {
        for w in wanted {
            assert!(self.has_text(w), "no <text> {w:?} in {:?}", self.texts);
        }
    }

    fn dots_by_colour(&self) -> BTreeMap<String, usize> {
        let mut m = BTreeMap::new();
        for (c, _) in &self.dots {
            *m.entry(c.clone()).or_default() += 1;
        }
        m
    }

    /// Stars are the 10-vertex polygons.
    fn stars_by_colour(&self) -> BTreeMap<String, usize> {
        let mut m = BTreeMap::new();
        for p in self.polygons.iter().filter(|p| p.points.len() == 10) {
            *m.entry(p.colour.clone()).or_default() += 1;
        }
        m
    }

    fn polylines_of(&self, colour: &str) -> Vec<&Shape> {
        self.polylines
            .iter()
            .filter(|p| p.colour == colour)
            .collect()
    }
}

/// The colour drawn exactly `count` times as a dot.
fn colour_with_dots(svg: &Svg, count: usize) -> String {
    let found: Vec<String> = svg
        .dots_by_colour()
        .into_iter()
        .filter(|&(_, n)| n == count)
        .map(|(c, _)| c)
        .collect();
    assert_eq!(
        found.len(),
        1,
        "one colour with {count} dots: {:?}",
        svg.dots_by_colour()
    );
    found[0].clone()
}

// ---------------------------------------------------------------------------------------------
// Sample data.

fn point(x: f64, y: f64, aligned: bool, label: Option<&str>) -> RdPoint {
    RdPoint {
        x,
        y,
        aligned,
        label: label.map(str::to_string),
    }
}

/// "frozen": 4 points (1 aligned), 3 knots; "co-trained": 6 points (2 aligned), no frontier.
fn rd_families() -> Vec<RdFamily> {
    vec![
        RdFamily {
            name: "frozen".into(),
            points: vec![
                point(0.1, 20.0, false, Some("α=0.01")),
                point(0.3, 5.0, false, Some("α=0.05")),
                point(0.5, 1.0, true, Some("α=0.17")),
                point(0.8, 0.2, false, None),
            ],
            frontier: vec![(0.1, 20.0), (0.3, 5.0), (0.5, 1.0)],
        },
        RdFamily {
            name: "co-trained".into(),
            points: vec![
                point(0.2, 30.0, false, None),
                point(0.4, 8.0, true, None),
                point(0.6, 2.0, true, None),
                point(0.7, 0.8, false, None),
                point(0.9, 0.3, false, None),
                point(1.0, 0.1, false, None),
            ],
            frontier: vec![],
        },
    ]
}

fn band(name: &str, x: Vec<f64>, level: f64) -> Band {
    let median: Vec<f64> = x
        .iter()
        .enumerate()
        .map(|(i, _)| level * (1.0 - 0.8f64.powi(i as i32)))
        .collect();
    Band {
        name: name.into(),
        lo: median.iter().map(|m| (m - 0.08).max(0.0)).collect(),
        hi: median.iter().map(|m| (m + 0.08).min(1.0)).collect(),
        median,
        x,
    }
}

fn trace(title: &str, n: usize, boundaries: Vec<usize>) -> Trace {
    let beta = (0..n)
        .map(|t| {
            if boundaries.iter().any(|&b| b.abs_diff(t) <= 1) {
                0.9
            } else {
                0.05 + 0.02 * (t % 3) as f64
            }
        })
        .collect();
    Trace {
        title: title.into(),
        beta,
        boundaries,
        threshold: 0.5,
    }
}

// ---------------------------------------------------------------------------------------------
// Fig. 7.

#[test]
fn rate_distortion_draws_every_point_once_and_stars_only_aligned() {
    let svg = rate_distortion(
        "Rate–distortion",
        "distortion (nats)",
        "rate (nats)",
        &rd_families(),
        false,
    )
    .expect("drawn");
    let s = parse(&svg);
    assert_eq!((s.width, s.height), (720.0, 480.0));
    s.assert_texts(&[
        "Rate–distortion",
        "distortion (nats)",
        "rate (nats)",
        "frozen",
        "co-trained",
        "subgoal-aligned",
        "α=0.01",
        "α=0.05",
        "α=0.17",
    ]);
    // Dots: the non-aligned points plus one legend marker per family, in distinct colours.
    assert_eq!(s.dots.len(), 3 + 1 + 4 + 1, "{:?}", s.dots_by_colour());
    let frozen = colour_with_dots(&s, 3 + 1);
    let cotrained = colour_with_dots(&s, 4 + 1);
    assert_ne!(frozen, cotrained);
    // Stars: one per aligned point in its family's colour, plus the neutral legend star.
    let stars = s.stars_by_colour();
    assert_eq!(stars.get(&frozen), Some(&1), "{stars:?}");
    assert_eq!(stars.get(&cotrained), Some(&2), "{stars:?}");
    assert_eq!(stars.values().sum::<usize>(), 1 + 2 + 1, "{stars:?}");
    // The frontier: its 3 knots plus the flat extension to the right edge, past every point.
    let lines = s.polylines_of(&frozen);
    let frontier: Vec<_> = lines.iter().filter(|l| l.points.len() == 4).collect();
    assert_eq!(frontier.len(), 1, "{lines:?}");
    let f = &frontier[0].points;
    assert_eq!(f[3].1, f[2].1, "the extension is flat");
    let rightmost_dot = s.dots.iter().map(|d| d.1.0).fold(f64::MIN, f64::max);
    assert!(
        f[3].0 > rightmost_dot,
        "{f:?} ends right of every dot ({rightmost_dot})"
    );
    // co-trained has no frontier: only its legend line.
    assert!(
        s.polylines_of(&cotrained)
            .iter()
            .all(|l| l.points.len() == 2)
    );
}

#[test]
fn rate_distortion_without_aligned_points_has_no_star_and_no_entry() {
    let mut families = rd_families();
    for f in &mut families {
        for p in &mut f.points {
            p.aligned = false;
        }
    }
    let s = parse(&rate_distortion("RD", "D", "R", &families, false).expect("drawn"));
    assert!(s.stars_by_colour().is_empty(), "{:?}", s.stars_by_colour());
    assert!(!s.has_text("subgoal-aligned"));
    assert_eq!(s.dots.len(), 4 + 1 + 6 + 1);
}

#[test]
fn rate_distortion_log_y_clamps_non_positive_rates_to_the_bottom() {
    let family = RdFamily {
        name: "forced".into(),
        points: vec![
            point(0.1, 1e3, false, None),
            point(0.2, 1.0, false, None),
            point(0.3, 1e-3, false, None),
            point(0.4, 0.0, false, None),
            point(0.5, -1.0, false, None),
        ],
        frontier: vec![(0.1, 1e3), (0.4, 0.0)],
    };
    let s = parse(&rate_distortion("RD", "D", "R (nats)", &[family], true).expect("drawn"));
    s.assert_texts(&["1e-3", "1", "1000", "forced"]);
    let colour = colour_with_dots(&s, 5 + 1);
    let ys: Vec<f64> = s
        .dots
        .iter()
        .filter(|d| d.0 == colour)
        .map(|d| d.1.1)
        .collect();
    // In data order; the legend marker comes last.
    let (data, _legend) = ys.split_at(5);
    assert!(
        data[0] < data[1] && data[1] < data[2],
        "decades go up the axis: {data:?}"
    );
    assert_eq!(data[3], data[4], "y = 0 and y < 0 both sit at the bottom");
    assert!(data[3] > data[2], "below 1e-3: {data:?}");
}

// ---------------------------------------------------------------------------------------------
// Fig. 8 / A5, Fig. 3/4.

#[test]
fn bands_draw_one_band_and_one_median_line_per_series() {
    let series = [
        band("tempo", (0..5).map(|i| f64::from(i) * 100.0).collect(), 0.9),
        band(
            "flat RL",
            (0..7).map(|i| f64::from(i) * 70.0).collect(),
            0.5,
        ),
    ];
    let svg = bands(
        "Success",
        "episodes",
        "success rate",
        &series,
        false,
        Some((0.0, 1.0)),
        Some(("chance", 0.25)),
    )
    .expect("drawn");
    let s = parse(&svg);
    s.assert_texts(&[
        "Success",
        "episodes",
        "success rate",
        "tempo",
        "flat RL",
        "chance",
    ]);
    let mut colours = BTreeSet::new();
    for b in &series {
        let n = b.x.len();
        let band: Vec<_> = s
            .polygons
            .iter()
            .filter(|p| p.points.len() == 2 * n)
            .collect();
        assert_eq!(band.len(), 1, "one band of 2×{n} vertices");
        let c = band[0].colour.clone();
        let medians: Vec<_> = s
            .polylines_of(&c)
            .into_iter()
            .filter(|l| l.points.len() == n)
            .collect();
        assert_eq!(medians.len(), 1, "one median line of {n} points in {c}");
        assert!(colours.insert(c), "distinct colours");
    }
    // The dashed reference line is in neither series colour.
    let dashed = s
        .polylines
        .iter()
        .filter(|l| !colours.contains(&l.colour))
        .count();
    assert!(dashed > 3, "{dashed} dashes");
}

#[test]
fn bands_log_x_draws_episode_zero_at_x_plus_one() {
    let x = vec![0.0, 1.0, 10.0, 100.0, 1000.0];
    let svg = bands(
        "Success",
        "episodes",
        "success",
        &[band("a", x, 1.0)],
        true,
        None,
        None,
    )
    .expect("x = 0 on a log axis is drawn");
    let s = parse(&svg);
    s.assert_texts(&["episodes + 1", "1", "10", "100", "1000"]);
    assert!(!s.has_text("episodes"));
    let line: Vec<_> = s.polylines.iter().filter(|l| l.points.len() == 5).collect();
    assert_eq!(line.len(), 1);
    let px: Vec<f64> = line[0].points.iter().map(|p| p.0).collect();
    assert!(
        px.windows(2).all(|w| w[0] < w[1]),
        "x increasing, none dropped: {px:?}"
    );
    // x+1 = 1, 2, 11, 101, 1001 on a log axis.
    let (d1, d2) = (px[3] - px[2], px[4] - px[3]);
    let expected = (101f64 / 11.0).ln() / (1001f64 / 101.0).ln();
    assert!((d1 / d2 - expected).abs() < 0.02, "log spacing: {px:?}");

    // Without a zero, x is drawn as given and the label is kept.
    let svg = bands(
        "S",
        "episodes",
        "success",
        &[band("a", vec![1.0, 10.0, 100.0], 1.0)],
        true,
        None,
        None,
    )
    .expect("drawn");
    let s = parse(&svg);
    assert!(s.has_text("episodes") && !s.has_text("episodes + 1"));
}

// ---------------------------------------------------------------------------------------------
// Fig. 6.

#[test]
fn beta_traces_stack_one_panel_per_trace() {
    let traces = [
        trace("episode 1", 60, vec![10, 25]),
        trace("episode 2", 60, vec![40]),
        trace("episode 3", 60, vec![]),
    ];
    let svg = beta_traces("β under subgoal boundaries", &traces).expect("drawn");
    let s = parse(&svg);
    s.assert_texts(&[
        "β under subgoal boundaries",
        "episode 1",
        "episode 2",
        "episode 3",
        "time step t",
        "β",
        "β_t",
        "subgoal boundary",
    ]);
    // One β line of 60 points per panel, panels top to bottom.
    let lines: Vec<_> = s
        .polylines
        .iter()
        .filter(|l| l.points.len() == 60)
        .collect();
    assert_eq!(lines.len(), 3);
    for w in lines.windows(2) {
        let bottom = w[0].points.iter().map(|p| p.1).fold(f64::MIN, f64::max);
        let top = w[1].points.iter().map(|p| p.1).fold(f64::MAX, f64::min);
        assert!(bottom < top, "panel below the previous one");
    }
    // Boundaries: vertical dashes, at 3 distinct x (10 and 25 in panel 1, 40 in panel 2).
    let vertical: Vec<_> = s
        .polylines
        .iter()
        .filter(|l| l.colour != "#000000") // the axes
        .filter(|l| l.points.len() >= 2 && l.points.iter().all(|p| p.0 == l.points[0].0))
        .collect();
    let colours: BTreeSet<_> = vertical.iter().map(|l| l.colour.clone()).collect();
    assert_eq!(colours.len(), 1, "boundaries in one colour: {colours:?}");
    assert_ne!(colours.first(), Some(&lines[0].colour));
    let xs: BTreeSet<i64> = vertical.iter().map(|l| l.points[0].0 as i64).collect();
    assert_eq!(xs.len(), 3, "{xs:?}");

    let one = parse(&beta_traces("β", &traces[..1]).expect("drawn"));
    let six = parse(&beta_traces("β", &[&traces[..], &traces[..]].concat()).expect("drawn"));
    assert_eq!(one.width, 720.0);
    assert!(
        six.height > s.height && s.height >= one.height,
        "height grows with traces"
    );
}

/// The by-layer figure's shape: three α over layers 0 … 4, a metric per panel.
fn layer_panels() -> Vec<Panel> {
    let layers: Vec<f64> = (0..=4).map(f64::from).collect();
    let alphas = |level: f64| -> Vec<Band> {
        ["α = 0.1", "α = 0.17", "α = 0.3"]
            .iter()
            .enumerate()
            .map(|(i, a)| band(a, layers.clone(), level * (0.6 + 0.2 * i as f64)))
            .collect()
    };
    vec![
        Panel {
            title: "F1".into(),
            y_label: "F1".into(),
            series: alphas(1.0),
            y_range: Some((0.0, 1.0)),
            reference: None,
        },
        Panel {
            title: "rate".into(),
            y_label: "rate (nats/step)".into(),
            series: alphas(3.0),
            y_range: None,
            reference: None,
        },
        Panel {
            title: "probe accuracy".into(),
            y_label: "accuracy".into(),
            series: vec![band("probe", layers.clone(), 0.7)],
            y_range: Some((0.0, 1.0)),
            reference: Some(("chance".into(), 0.25)),
        },
    ]
}

#[test]
fn panels_stack_one_panel_per_metric_with_a_colour_per_series() {
    let p = layer_panels();
    let s = parse(&panels("By layer", "controlled layer", &p).expect("drawn"));
    s.assert_texts(&[
        "By layer",
        "F1",
        "rate (nats/step)",
        "probe accuracy",
        "controlled layer",
        "α = 0.17",
        "probe",
        "chance",
    ]);
    // One median line of 5 points per series: 3 + 3 + 1, panels top to bottom.
    let lines: Vec<_> = s.polylines.iter().filter(|l| l.points.len() == 5).collect();
    assert_eq!(lines.len(), 7, "{:?}", s.polylines.len());
    let top = |l: &Shape| l.points.iter().map(|p| p.1).fold(f64::MAX, f64::min);
    let bottom = |l: &Shape| l.points.iter().map(|p| p.1).fold(f64::MIN, f64::max);
    assert!(bottom(lines[2]) < top(lines[3]) && bottom(lines[5]) < top(lines[6]));
    // A series keeps its colour in every panel.
    for i in 0..3 {
        assert_eq!(lines[i].colour, lines[i + 3].colour, "series {i}");
    }
    assert!(s.height > 480.0 && s.width == 720.0);
    let one = parse(&panels("By layer", "layer", &p[..1]).expect("drawn"));
    assert!(s.height > one.height, "height grows with panels");
}

// ---------------------------------------------------------------------------------------------
// Bad input.

#[test]
fn empty_input_is_an_error() {
    let empty = |r: Result<String, PlotError>| matches!(r, Err(PlotError::Empty(_)));
    assert!(empty(rate_distortion("t", "x", "y", &[], false)));
    let nothing = RdFamily {
        name: "none".into(),
        points: vec![],
        frontier: vec![],
    };
    assert!(empty(rate_distortion("t", "x", "y", &[nothing], true)));
    assert!(empty(bands("t", "x", "y", &[], false, None, None)));
    assert!(empty(bands(
        "t",
        "x",
        "y",
        &[band("a", vec![], 1.0)],
        true,
        None,
        None
    )));
    assert!(empty(beta_traces("t", &[])));
    assert!(empty(beta_traces("t", &[trace("a", 0, vec![])])));
    assert!(empty(panels("t", "x", &[])));
    let mut p = layer_panels();
    p[1].series.clear();
    assert!(empty(panels("t", "x", &p)));
}

#[test]
fn non_finite_data_is_an_error() {
    let nonfinite = |r: Result<String, PlotError>| matches!(r, Err(PlotError::NonFinite(_)));
    let mut f = rd_families();
    f[1].points[2].y = f64::NAN;
    assert!(nonfinite(rate_distortion("t", "x", "y", &f, false)));
    let mut f = rd_families();
    f[0].frontier[1].0 = f64::INFINITY;
    assert!(nonfinite(rate_distortion("t", "x", "y", &f, true)));

    for field in 0..4 {
        let mut b = band("a", vec![1.0, 2.0, 3.0], 1.0);
        [&mut b.x, &mut b.median, &mut b.lo, &mut b.hi][field][1] = f64::NAN;
        assert!(
            nonfinite(bands("t", "x", "y", &[b], false, None, None)),
            "field {field}"
        );
    }
    let b = band("a", vec![1.0, 2.0, 3.0], 1.0);
    assert!(nonfinite(bands(
        "t",
        "x",
        "y",
        std::slice::from_ref(&b),
        false,
        None,
        Some(("c", f64::NAN))
    )));
    assert!(nonfinite(bands(
        "t",
        "x",
        "y",
        &[b],
        false,
        Some((0.0, f64::NAN)),
        None
    )));

    let mut t = trace("a", 10, vec![3]);
    t.beta[4] = f64::NAN;
    assert!(nonfinite(beta_traces("t", &[t])));
}

#[test]
fn malformed_data_is_an_error() {
    let invalid = |r: Result<String, PlotError>| matches!(r, Err(PlotError::Invalid(_)));
    let mut b = band("a", vec![1.0, 2.0, 3.0], 1.0);
    b.hi.pop();
    assert!(invalid(bands("t", "x", "y", &[b], false, None, None)));
    let b = band("a", vec![-1.0, 2.0, 3.0], 1.0);
    assert!(invalid(bands(
        "t",
        "x",
        "y",
        std::slice::from_ref(&b),
        true,
        None,
        None
    )));
    assert!(bands("t", "x", "y", std::slice::from_ref(&b), false, None, None).is_ok());
    assert!(invalid(bands(
        "t",
        "x",
        "y",
        &[b],
        false,
        Some((1.0, 0.0)),
        None
    )));
    let mut f = rd_families();
    f[0].frontier.reverse();
    assert!(invalid(rate_distortion("t", "x", "y", &f, false)));
    assert!(invalid(beta_traces("t", &[trace("a", 10, vec![10])])));
    let mut t = trace("a", 10, vec![]);
    t.beta[0] = 1.5;
    assert!(invalid(beta_traces("t", &[t])));
    let mut p = layer_panels();
    p[2].series[0].lo.pop();
    assert!(invalid(panels("t", "x", &p)));
    let mut p = layer_panels();
    p[0].y_range = Some((1.0, 1.0));
    assert!(invalid(panels("t", "x", &p)));
}

// ---------------------------------------------------------------------------------------------
// Samples for a look.

#[test]
fn sample_figures() {
    let rd_log = RdFamily {
        name: "CompILE".into(),
        points: vec![
            point(0.15, 300.0, false, None),
            point(0.35, 12.0, false, Some("β=4")),
            point(0.55, 0.0, false, Some("β=16")),
        ],
        frontier: vec![(0.15, 300.0), (0.35, 12.0), (0.55, 1e-3)],
    };
    let mut families = rd_families();
    families.push(rd_log);
    let layers: Vec<Band> = ["layer 2", "layer 4", "layer 6"]
        .iter()
        .enumerate()
        .map(|(i, name)| {
            band(
                name,
                (0..=10).map(|k| f64::from(k) * 1000.0).collect(),
                0.4 + 0.25 * i as f64,
            )
        })
        .collect();
    let samples = [
        (
            "rate_distortion.svg",
            rate_distortion(
                "Rate–distortion by condition",
                "distortion: action NLL (nats/step)",
                "rate: KL (nats/step)",
                &families,
                true,
            ),
        ),
        (
            "bands.svg",
            bands(
                "Success vs episodes (median, IQR over seeds)",
                "episodes",
                "success rate",
                &layers,
                true,
                Some((0.0, 1.0)),
                Some(("chance", 0.25)),
            ),
        ),
        (
            "panels.svg",
            panels(
                "Metacontroller by controlled layer",
                "controlled layer (0 = embedding)",
                &layer_panels(),
            ),
        ),
        (
            "beta_traces.svg",
            beta_traces(
                "Switching gate β_t under true subgoal boundaries",
                &[
                    trace("trajectory 1", 80, vec![12, 37, 61]),
                    trace("trajectory 2", 80, vec![20, 55]),
                    trace("trajectory 3", 80, vec![33]),
                ],
            ),
        ),
    ];
    let dir = std::env::var_os("TEMPO_PLOT_SAMPLES").map(std::path::PathBuf::from);
    if let Some(dir) = &dir {
        std::fs::create_dir_all(dir).expect("sample dir");
    }
    for (name, svg) in samples {
        let svg = svg.unwrap_or_else(|e| panic!("{name}: {e}"));
        parse(&svg);
        if let Some(dir) = &dir {
            std::fs::write(dir.join(name), svg).expect("sample written");
        }
    }
}
