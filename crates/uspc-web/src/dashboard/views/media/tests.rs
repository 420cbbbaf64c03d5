use super::*;

fn video(id: i64, round: u64, episode: u64, cost: f64) -> MediaInfo {
    let page = format!("/runs/1/media/{id}");
    MediaInfo {
        id,
        worker_id: "w<0>".into(),
        round_env_step: round,
        model_version: round / 10,
        episode,
        steps: 100,
        reward: 2.5,
        cost,
        bytes: 4096,
        created_ms: 0,
        file: format!("{page}.mp4"),
        page,
    }
}

#[test]
fn rounds_are_newest_first_with_the_costliest_marked() {
    let videos = [
        video(1, 100, 0, 3.0),
        video(2, 100, 1, 7.0),
        video(3, 100, 2, 7.0),
        video(4, 200, 0, 0.0),
    ];
    let html = section(&videos).into_string();
    let newest = html.find("data-round=\"200\"").unwrap();
    let older = html.find("data-round=\"100\"").unwrap();
    assert!(newest < older, "newest round first");
    assert!(
        html.contains("<tr data-media-id=\"2\" class=\"costliest\">"),
        "{html}"
    );
    assert!(
        !html.contains("<tr data-media-id=\"3\" class=\"costliest\">"),
        "ties: the first"
    );
    assert!(
        html.contains("<tr data-media-id=\"4\" class=\"costliest\">"),
        "one per round"
    );
    assert_eq!(html.matches("span class=\"badge costliest\"").count(), 2);
    assert!(html.contains("href=\"/runs/1/media/2\""));
    assert!(html.contains("href=\"/runs/1/media/2.mp4\""));
    assert!(html.contains("w&lt;0&gt;"), "worker ids are escaped");
}

#[test]
fn no_videos_is_one_line() {
    let html = section(&[]).into_string();
    assert!(html.contains("No videos yet"));
    assert!(!html.contains("<table"));
}

#[test]
fn the_view_plays_the_file_or_says_why_not() {
    let v = video(9, 300, 4, 1.0);
    let ok = MediaPage {
        run_id: 1,
        run_name: "r",
        info: &v,
        file: Ok(()),
    };
    let html = media_page(&ok, "/static/media.js").into_string();
    assert!(
        html.contains("<video id=\"episode-video\" controls preload=\"metadata\""),
        "{html}"
    );
    assert!(html.contains("src=\"/runs/1/media/9.mp4\""));
    assert!(html.contains("<script src=\"/static/media.js\" defer>"));
    let bad = MediaPage {
        file: Err("The file of video 9 is missing.".into()),
        ..ok
    };
    let html = media_page(&bad, "/static/media.js").into_string();
    assert!(!html.contains("<video"));
    assert!(!html.contains("<script"));
    assert!(html.contains("The file of video 9 is missing."));
}
