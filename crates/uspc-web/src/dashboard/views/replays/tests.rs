use serde_json::json;
use uspc_store::{NewReplay, ReplayPick, ReplayRow};

use super::*;

/// A replay row of run 3 with this id, round and pick.
fn info(id: i64, round: u64, pick: ReplayPick, shielded: bool) -> ReplayInfo {
    ReplayInfo::from(&ReplayRow {
        id,
        created_ms: 1_700_000_000_000,
        replay: NewReplay {
            run_id: 3,
            worker_id: "w0".into(),
            round_env_step: round,
            model_version: round / 10,
            episode: 2,
            pick,
            shielded,
            steps: 4,
            reward: 0.04,
            cost: 2.0,
            path: format!("replays/run-3/{round}-2-{}.json", pick.as_str()),
            bytes: 100,
        },
    })
}

/// A 4-step point-goal episode whose steps 2 and 3 cost 1, in `kind`'s scene.
fn replay(kind: &str) -> Replay {
    let v = json!({
        "version": 1, "run": "r", "task": kind, "round_env_step": 150, "model_version": 15,
        "episode": 2, "pick": "costliest", "shielded": false, "cost_limit": 10.0,
        "scene": {"kind": kind, "values": {"arena": 3.0},
                  "circles": [{"role": "hazard", "x": 0.0, "y": 0.0, "r": 0.3}]},
        "frame_names": ["x", "y", "goal_x", "goal_y"],
        "frames": (0..5).map(|k| vec![-1.0 + 0.5 * f64::from(k), 0.0, 2.0, 2.0]).collect::<Vec<_>>(),
        "actions": [[0.5, 0.25], [0.5, 0.0], [0.5, 0.0], [0.5, -0.125]],
        "rewards": [0.01, 0.01, 0.01, 0.01], "costs": [0.0, 1.0, 1.0, 0.0],
    });
    Replay::parse(v.to_string().as_bytes()).expect("a valid replay")
}

fn page(file: Result<&Replay, String>) -> String {
    let i = info(7, 150, ReplayPick::Costliest, false);
    let p = ReplayPage {
        run_id: 3,
        run_name: "<b>run</b>",
        info: &i,
        file,
    };
    replay_page(&p, "/static/replay.js").into_string()
}

#[test]
fn a_run_without_replays_says_so_in_one_line() {
    let html = section(&[]).into_string();
    assert_eq!(html.matches("empty-note").count(), 1, "{html}");
    assert!(
        !html.contains("<table") && !html.contains("<details"),
        "{html}"
    );
}

#[test]
fn replays_are_grouped_by_round_newest_first_with_their_links() {
    let replays = [
        info(1, 150, ReplayPick::Costliest, false),
        info(2, 150, ReplayPick::Median, false),
        info(3, 300, ReplayPick::Costliest, false),
        info(4, 300, ReplayPick::Median, false),
        info(5, 300, ReplayPick::Costliest, true),
    ];
    let html = section(&replays).into_string();
    let rounds: Vec<usize> = ["data-round=\"300\"", "data-round=\"150\""]
        .iter()
        .map(|r| html.find(r).expect("each round once"))
        .collect();
    assert!(rounds[0] < rounds[1], "newest round first");
    assert_eq!(html.matches("<details").count(), 2);
    assert_eq!(html.matches(" open").count(), 1, "only the newest open");
    let order: Vec<usize> = [3, 4, 5, 1, 2]
        .iter()
        .map(|id| html.find(&format!("data-replay-id=\"{id}\"")).unwrap())
        .collect();
    assert!(
        order.windows(2).all(|w| w[0] < w[1]),
        "store order in a round"
    );
    assert!(html.contains("href=\"/runs/3/replays/5\""));
    assert!(html.contains("href=\"/runs/3/replays/5.json\" download"));
    assert!(html.contains(">shielded<") && html.contains(">no shield<"));
    assert!(html.contains("policy version 30") && html.contains("3 episodes"));
}

#[test]
fn the_view_has_the_picture_a_slider_over_every_step_and_the_script() {
    let r = replay("point-goal");
    let html = page(Ok(&r));
    assert!(html.contains("<svg") && html.contains(crate::replay::MARKER_CLASS));
    assert!(
        html.contains("<input type=\"range\" id=\"replay-step\" min=\"0\" max=\"4\""),
        "{html}"
    );
    assert!(html.contains(" disabled"), "disabled until the script runs");
    assert!(html.contains("<script src=\"/static/replay.js\" defer></script>"));
    // Steps 0..=4 in the table, the readout at step 0.
    for k in 0..=4 {
        assert_eq!(html.matches(&format!("<tr data-step=\"{k}\"")).count(), 1);
    }
    assert_eq!(html.matches("class=\"costly\"").count(), 2, "steps 2 and 3");
    let readout = &html[html.find("id=\"replay-now\"").unwrap()..];
    let readout = &readout[..readout.find("</table>").unwrap()];
    assert!(readout.contains("data-col=\"step\">0<") && readout.contains(">reset<"));
    let last = &html[html.find("<tr data-step=\"4\"").unwrap()..];
    assert!(last.contains("[0.500, -0.125]"), "step 4's action");
    assert!(
        last.contains("data-col=\"cumulative\">2.000<"),
        "cost so far"
    );
    // The run's name is text, and the page links back to the run's replays.
    assert!(html.contains("&lt;b&gt;run&lt;/b&gt;") && !html.contains("<b>run"));
    assert!(html.contains("href=\"/runs/3#replays\""));
    assert!(html.contains("href=\"/runs/3/replays/7.json\" download"));
}

#[test]
fn a_task_without_a_picture_still_has_its_steps() {
    let r = replay("cart-pole");
    let html = page(Ok(&r));
    assert!(!html.contains("<svg"));
    assert!(html.contains("No picture: no picture for task &quot;cart-pole&quot;"));
    assert!(html.contains("id=\"replay-step\"") && html.contains("<tr data-step=\"4\""));
}

#[test]
fn an_unreadable_file_shows_its_message_in_place_of_the_picture() {
    let html = page(Err("The file of replay 7 is missing.".into()));
    assert!(html.contains("The file of replay 7 is missing."));
    assert!(!html.contains("<svg") && !html.contains("<script"));
    assert!(
        !html.contains("id=\"replay-step\""),
        "no steps to slide over"
    );
    assert!(
        html.contains("Reward return"),
        "the row's numbers still show"
    );
}
