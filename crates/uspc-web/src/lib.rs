//! # uspc-web: what people look at
//!
//! The dashboard `uspc serve` runs on its own port and the results report `uspc report`
//! writes, both read from the [`uspc_store::Store`]. No candle, tonic or learning core here
//! (checked by `tests/it/layers_are_pure.rs` at the workspace root): pages and plots are built
//! from stored rows, and what needs the core's knowledge (an algorithm's base) is passed in.
//!
//! ## Layout
//! - [`dashboard`]: the axum router, its pages and charts (maud), CSV and Prometheus
//!   exports, access control and HTTPS serving.
//! - [`report`]: an experiment's Table-1 measures, comparisons with bootstrap intervals, the
//!   plots, and the files `uspc report` writes (JSON, CSV, Markdown, SVG, PNG).
//! - [`replay`]: episode replay files (read into this crate's own types, checked) and the
//!   picture of each built-in task drawn from one: arenas, paths coloured by cost, step marks.
//! - [`svg`]: the one chart engine both draw with: [`svg::Axis`], [`svg::Scale`],
//!   [`svg::Frame`], [`svg::Legend`], the palette and the tick rule; bands clipped to the plot.
//! - [`access_limit`]: the wrong-token budget per client address, which the dashboard and the
//!   gRPC server (`uspc-server`) share.
//! - [`csv_safe`]: spreadsheet-safe text cells for every CSV written.

pub mod access_limit;
pub mod csv_safe;
pub mod dashboard;
pub mod replay;
pub mod report;
pub mod svg;
