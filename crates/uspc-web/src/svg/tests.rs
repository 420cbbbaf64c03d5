use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;

fn frame(x: Axis, y: Axis) -> Frame {
    Frame {
        x_axis: x,
        y_axis: y,
        left: 70.0,
        top: 36.0,
        width: 480.0,
        height: 294.0,
    }
}

fn parse_points(attr: &str) -> Vec<(f64, f64)> {
    attr.split(' ')
        .filter(|p| !p.is_empty())
        .map(|p| {
            let (x, y) = p.split_once(',').expect("x,y");
            (x.parse().expect("x"), y.parse().expect("y"))
        })
        .collect()
}

#[test]
fn axis_ranges_are_never_empty_and_hold_their_ticks() {
    let cases = [
        ("flat", 3.0, 3.0),
        ("zero", 0.0, 0.0),
        ("nan", f64::NAN, 1.0),
        ("reversed", 2.0, 1.0),
        ("normal", -1.2, 7.9),
        ("huge", 0.0, 3e7),
        ("tiny", 1e-6, 3e-6),
    ];
    for (name, lo, hi) in cases {
        for axis in [Axis::fit(lo, hi, 5.0), Axis::fixed(lo, hi, 5.0)] {
            assert!(axis.lo < axis.hi, "{name}: {axis:?}");
            assert!(!axis.ticks.is_empty(), "{name}: no ticks");
            let slack = (axis.hi - axis.lo) * 1e-6;
            assert!(
                axis.ticks
                    .iter()
                    .all(|t| *t >= axis.lo - slack && *t <= axis.hi + slack),
                "{name}: ticks outside {axis:?}"
            );
        }
    }
    let rate = Axis::fixed(0.0, 1.0, 5.0);
    assert_eq!((rate.lo, rate.hi), (0.0, 1.0), "a fixed range is kept");
}

#[test]
fn bands_stay_inside_the_plot_whatever_their_spread() {
    // Property: random bands (spreads far beyond the axis, negative lows on a [0, 1] rate
    // axis) only ever produce points on or inside the plot area.
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for case in 0..200 {
        let f = frame(Axis::fit(0.0, 10.0, 6.0), Axis::fixed(0.0, 1.0, 5.0));
        let band: Vec<(f64, f64, f64)> = (0..20)
            .map(|i| {
                let m: f64 = rng.random_range(-0.5..1.5);
                let s: f64 = rng.random_range(0.0..3.0);
                (f64::from(i) / 2.0, m - s, m + s)
            })
            .collect();
        for (x, y) in parse_points(&f.band(&band)) {
            assert!(
                (f.left..=f.right()).contains(&x) && (f.top..=f.bottom()).contains(&y),
                "case {case}: ({x}, {y}) outside the plot"
            );
        }
    }
}

#[test]
fn a_band_of_a_measure_that_cannot_be_negative_stays_at_or_above_zero() {
    let f = frame(Axis::fit(0.0, 4.0, 6.0), Axis::fixed(0.0, 1.0, 5.0));
    let zero = f.y().px(0.0);
    let band = [(0.0, -0.4, 0.6), (4.0, -1.0, 0.2)];
    let pts = parse_points(&f.band(&band));
    assert_eq!(pts.len(), 4);
    assert!(pts.iter().all(|(_, y)| *y <= zero + 1e-9), "{pts:?}");
}

#[test]
fn coordinates_and_labels_are_never_nan() {
    assert_eq!(coord(f64::NAN), "0");
    assert_eq!(coord(f64::INFINITY), "0");
    assert_eq!(coord(1.5), "1.5");
    assert_eq!(coord(-0.001), "0");
    let f = frame(Axis::fit(f64::NAN, f64::NAN, 6.0), Axis::fit(0.0, 0.0, 5.0));
    let pts = f.points(&[(f64::NAN, 1.0), (0.5, 0.0)]);
    assert!(!pts.contains("NaN") && !pts.contains("inf"), "{pts}");
    assert_eq!(parse_points(&pts).len(), 1, "the NaN point is dropped");
}

#[test]
fn tick_labels_are_short_and_one_rule_for_every_chart() {
    let cases = [
        (0.300_000_000_000_000_04, "0.3"),
        (-0.0, "0"),
        (1500.0, "1.5k"),
        (2000.0, "2k"),
        (25000.0, "25k"),
        (2.5e6, "2.5M"),
        (0.35, "0.35"),
        (25.0, "25"),
        (0.0001, "1.0e-4"),
    ];
    for (v, want) in cases {
        assert_eq!(tick_label(v), want, "{v}");
    }
}

#[test]
fn downsample_bounds_points_and_drops_nan() {
    let pts: Vec<(f64, f64)> = (0..2000)
        .map(|i| (f64::from(i), f64::from(i % 7)))
        .collect();
    let d = downsample(&pts, 500);
    assert_eq!(d.len(), 500);
    assert!(d.iter().all(|(x, y)| x.is_finite() && y.is_finite()));
    let with_nan = vec![(0.0, f64::NAN), (1.0, 2.0)];
    assert_eq!(downsample(&with_nan, 500), vec![(1.0, 2.0)]);
}

#[test]
fn rolling_mean_uses_the_window() {
    let xs = [1.0, 2.0, 3.0, 4.0];
    let vs = [1.0, 0.0, 1.0, 1.0];
    let r = rolling_mean(&xs, &vs, 2);
    assert_eq!(r, vec![(1.0, 1.0), (2.0, 0.5), (3.0, 0.5), (4.0, 1.0)]);
}

#[test]
fn legend_rows_wrap_within_their_width() {
    let mut legend = Legend::default();
    for i in 0..6 {
        legend.push(format!("series number {i}"), colour(i), Mark::Line);
    }
    legend.push("limit", LIMIT_COLOUR, Mark::Dashed);
    assert_eq!(
        legend.row_count(64.0, 624.0),
        2,
        "three a row, the limit fits the second"
    );
    assert_eq!(Legend::default().row_count(64.0, 624.0), 0);
    let svg = legend.rows(64.0, 624.0, 8.0).into_string();
    assert_eq!(svg.matches("class=\"legend\"").count(), 7);
    assert_eq!(svg.matches("stroke-dasharray").count(), 1);
}

#[test]
fn documents_escape_their_title() {
    let doc = document(100.0, 50.0, "a <b> & \"c\"", 10.0, maud::html! {});
    assert!(doc.contains("a &lt;b&gt; &amp; &quot;c&quot;"), "{doc}");
    assert!(!doc.contains("<b>"));
}
