//! Legends: entries (a label, a colour, a mark) laid out in wrapped rows above a plot (the
//! dashboard) or in a column beside it (the report).

use maud::{html, Markup};

use super::coord;

/// Approximate width of one legend character at 11 px (labels are measured, not rendered).
const CHAR_WIDTH: f64 = 6.4;
/// Height of one legend row or column entry.
pub const ROW: f64 = 16.0;
/// Longest label drawn in a row layout, in characters (row space is fixed).
const MAX_ROW_LABEL: usize = 40;

/// How an entry's sample is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mark {
    /// A solid line (a series).
    Line,
    /// A dashed line (a reference line).
    Dashed,
    /// A filled dot (a disc or a point of a scene).
    Dot,
}

/// One legend entry.
#[derive(Debug, Clone, PartialEq)]
pub struct LegendEntry {
    /// Its text.
    pub label: String,
    /// Its colour.
    pub colour: &'static str,
    /// Its sample.
    pub mark: Mark,
}

/// A chart's legend, in entry order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Legend {
    /// The entries.
    pub entries: Vec<LegendEntry>,
}

/// Where one entry goes.
struct Placed<'a> {
    entry: &'a LegendEntry,
    label: String,
    x: f64,
    y: f64,
}

impl Legend {
    /// Adds an entry.
    pub fn push(&mut self, label: impl Into<String>, colour: &'static str, mark: Mark) {
        self.entries.push(LegendEntry {
            label: label.into(),
            colour,
            mark,
        });
    }

    /// How many rows [`Legend::rows`] takes between `left` and `right`.
    pub fn row_count(&self, left: f64, right: f64) -> usize {
        self.row_layout(left, right, 0.0)
            .iter()
            .map(|p| ((p.y / ROW) as usize) + 1)
            .max()
            .unwrap_or(0)
    }

    /// Entries left to right from `left`, starting a new row where one would pass `right`;
    /// the first row's centre line at `top`.
    pub fn rows(&self, left: f64, right: f64, top: f64) -> Markup {
        draw(&self.row_layout(left, right, top), 18.0)
    }

    /// Entries one under another from (`x`, `top`), full labels.
    pub fn column(&self, x: f64, top: f64) -> Markup {
        let placed: Vec<Placed> = self
            .entries
            .iter()
            .enumerate()
            .map(|(i, e)| Placed {
                entry: e,
                label: e.label.clone(),
                x,
                y: top + i as f64 * ROW,
            })
            .collect();
        draw(&placed, 14.0)
    }

    fn row_layout(&self, left: f64, right: f64, top: f64) -> Vec<Placed<'_>> {
        let (mut x, mut row) = (left, 0usize);
        self.entries
            .iter()
            .map(|e| {
                let label = truncate(&e.label, MAX_ROW_LABEL);
                let w = 22.0 + label.chars().count() as f64 * CHAR_WIDTH + 16.0;
                if x > left && x + w > right {
                    x = left;
                    row += 1;
                }
                let placed = Placed {
                    entry: e,
                    label,
                    x,
                    y: top + row as f64 * ROW,
                };
                x += w;
                placed
            })
            .collect()
    }
}

fn draw(placed: &[Placed], sample: f64) -> Markup {
    html! {
        @for p in placed {
            @let (x, y) = (coord(p.x), coord(p.y));
            @match p.entry.mark {
                Mark::Line => {
                    line.legend-mark x1=(x) x2=(coord(p.x + sample)) y1=(y) y2=(y)
                        stroke=(p.entry.colour) stroke-width="3" {}
                }
                Mark::Dashed => {
                    line.legend-mark x1=(x) x2=(coord(p.x + sample)) y1=(y) y2=(y)
                        stroke=(p.entry.colour) stroke-width="2" stroke-dasharray="5 3" {}
                }
                Mark::Dot => {
                    circle.legend-mark cx=(coord(p.x + sample / 2.0)) cy=(y) r="4.5"
                        fill=(p.entry.colour) {}
                }
            }
            text.legend x=(coord(p.x + sample + 4.0)) y=(coord(p.y + 4.0)) font-size="11"
                fill="#1d2330" { (p.label) }
        }
    }
}

/// At most `max` characters, with an ellipsis when cut.
fn truncate(s: &str, max: usize) -> String {
    if s.chars().count() <= max {
        s.to_string()
    } else {
        let mut t: String = s.chars().take(max.saturating_sub(1)).collect();
        t.push('…');
        t
    }
}
