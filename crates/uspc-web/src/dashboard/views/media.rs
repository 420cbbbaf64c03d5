//! The Videos section of a run's page (the uploaded evaluation episode videos, by round, the
//! round's costliest marked) and the video view: the player and the episode's numbers.

use std::collections::BTreeMap;

use maud::{html, Markup};

use super::super::data::{format_count, format_num, format_time, MediaInfo};
use super::{layout, stat};

/// The id of the `<video>` element the view's script marks.
pub const VIDEO_ID: &str = "episode-video";

/// One evaluation round's videos, by episode.
struct Round<'a> {
    env_step: u64,
    videos: Vec<&'a MediaInfo>,
    /// The id of the round's costliest video (the first listed among ties).
    costliest: Option<i64>,
}

/// The rounds of `videos`, newest first: the latest policy is what one looks at first.
fn rounds(videos: &[MediaInfo]) -> Vec<Round<'_>> {
    let mut by_step: BTreeMap<u64, Vec<&MediaInfo>> = BTreeMap::new();
    for v in videos {
        by_step.entry(v.round_env_step).or_default().push(v);
    }
    by_step
        .into_iter()
        .rev()
        .map(|(env_step, videos)| Round {
            env_step,
            costliest: costliest(&videos),
            videos,
        })
        .collect()
}

fn costliest(videos: &[&MediaInfo]) -> Option<i64> {
    let mut best: Option<&MediaInfo> = None;
    for v in videos {
        if best.is_none_or(|b| v.cost > b.cost) {
            best = Some(v);
        }
    }
    best.map(|b| b.id)
}

/// The run page's Videos section: a collapsible table per round (the newest open), or one
/// line when the run has none.
pub fn section(videos: &[MediaInfo]) -> Markup {
    let rounds = rounds(videos);
    html! {
        h2 id="videos" { "Videos" }
        @if rounds.is_empty() {
            div.card.empty-note { "No videos yet: a worker started with --record-video uploads its evaluation episodes." }
        } @else {
            @for (i, r) in rounds.iter().enumerate() {
                details.media-round open[i == 0] data-round=(r.env_step) {
                    summary {
                        "Evaluation at env step " (format_count(r.env_step))
                        " · " (r.videos.len()) " videos"
                    }
                    (round_table(r))
                }
            }
        }
    }
}

/// One round's videos: which episode, what it got, the costliest marked, and the link.
fn round_table(r: &Round<'_>) -> Markup {
    html! {
        table.data.media {
            thead { tr {
                th.num { "Episode" } th { "Worker" } th.num { "Steps" } th.num { "Reward" }
                th.num { "Cost" } th { "" } th { "Video" }
            } }
            tbody {
                @for v in &r.videos {
                    @let top = r.costliest == Some(v.id);
                    tr data-media-id=(v.id) class=[top.then_some("costliest")] {
                        td.num { (v.episode) }
                        td.mono { (v.worker_id) }
                        td.num { (format_count(v.steps)) }
                        td.num { (format_num(Some(v.reward))) }
                        td.num { (format_num(Some(v.cost))) }
                        td { @if top { span.badge.costliest { "costliest" } } }
                        td.links { a href=(v.page) { "watch" } a href=(v.file) download { "MP4" } }
                    }
                }
            }
        }
    }
}

/// What the video view shows of its run and file.
pub struct MediaPage<'a> {
    /// The run's id.
    pub run_id: i64,
    /// The run's name.
    pub run_name: &'a str,
    /// The video's row.
    pub info: &'a MediaInfo,
    /// Whether the file can be served, or why not (a message for the user, no internals).
    pub file: Result<(), String>,
}

/// `/runs/{id}/media/{mid}`: the player (or the reason there is none) and the episode's
/// numbers. `script` is the script's URL.
pub fn media_page(p: &MediaPage<'_>, script: &str) -> Markup {
    let i = p.info;
    let title = format!(
        "{}: video of episode {} at env step {}",
        p.run_name,
        i.episode,
        format_count(i.round_env_step)
    );
    let body = html! {
        div.sub { a href={"/runs/" (p.run_id) "#videos"} { "← " (p.run_name) } }
        h1 { "Video: episode " (i.episode) }
        div.sub {
            "evaluation at env step " (format_count(i.round_env_step)) " · policy version "
            (i.model_version) " · worker " (i.worker_id) " · recorded " (format_time(i.created_ms))
        }
        div.stats {
            (stat("Steps", html!{ (format_count(i.steps)) }))
            (stat("Reward return", html!{ (format_num(Some(i.reward))) }))
            (stat("Cost return", html!{ (format_num(Some(i.cost))) }))
            (stat("File", html!{ (format_count(i.bytes)) " bytes" }))
        }
        @match &p.file {
            Ok(()) => {
                div.card.player {
                    video id=(VIDEO_ID) controls preload="metadata" muted playsinline src=(i.file) {
                        "This browser shows no video; " a href=(i.file) download { "download the MP4" } "."
                    }
                    div.sub { a href=(i.file) download { "download MP4" } }
                }
                script src=(script) defer {}
            }
            Err(message) => { div.card.error.media-error { p { (message) } } }
        }
    };
    layout(&title, false, body)
}

#[cfg(test)]
mod tests;
