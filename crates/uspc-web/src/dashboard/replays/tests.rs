use std::path::PathBuf;

use uspc_store::{NewReplay, ReplayPick};

use super::*;
use crate::dashboard::views::replays::{READOUT_ID, SLIDER_ID, STEPS_ID};
use crate::replay::{MARKER_CLASS, STEP_CLASS};

fn row(path: &str, bytes: u64) -> ReplayRow {
    ReplayRow {
        id: 9,
        created_ms: 0,
        replay: NewReplay {
            run_id: 2,
            worker_id: "w0".into(),
            round_env_step: 150,
            model_version: 15,
            episode: 1,
            pick: ReplayPick::Median,
            shielded: true,
            steps: 3,
            reward: 0.0,
            cost: 0.0,
            path: path.into(),
            bytes,
        },
    }
}

/// A fresh directory under the system's temporary directory (removed on drop).
struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Dir {
        let p = std::env::temp_dir().join(format!("uspc-web-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(p.join("replays")).unwrap();
        Dir(p)
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[test]
fn replay_urls_are_an_id_or_an_id_dot_json() {
    assert_eq!(parse_wanted("12").unwrap(), Wanted::View(12));
    assert_eq!(parse_wanted("12.json").unwrap(), Wanted::Json(12));
    for bad in [
        "",
        ".json",
        "x",
        "-1",
        "12.csv",
        "12.json.json",
        "99999999999999999999",
    ] {
        let e = parse_wanted(bad).unwrap_err();
        assert_eq!(e.status(), StatusCode::BAD_REQUEST, "{bad:?}");
        assert!(e.to_string().contains("Replay ids are numbers"), "{e}");
    }
}

#[test]
fn files_are_read_only_inside_the_data_directory_at_their_recorded_size() {
    let dir = Dir::new("read");
    std::fs::write(dir.0.join("replays/a.json"), b"{\"a\": 1}").unwrap();
    let d = Some(dir.0.as_path());
    assert_eq!(
        read_file(d, &row("replays/a.json", 8)).unwrap(),
        b"{\"a\": 1}"
    );
    let faults = [
        (None, row("replays/a.json", 8)),
        (d, row("../a.json", 8)),
        (d, row("/etc/hostname", 8)),
        (d, row("replays/./a.json", 8)),
        (d, row("replays/gone.json", 8)),
        (d, row("replays/a.json", 9)),
        (d, row("replays", 8)),
    ];
    let got: Vec<String> = faults
        .iter()
        .map(|(d, r)| match read_file(*d, r) {
            Ok(_) => "read".into(),
            Err(e) => format!("{e:?}")
                .split(['(', ' '])
                .next()
                .unwrap()
                .to_string(),
        })
        .collect();
    assert_eq!(
        got,
        [
            "NoDataDir",
            "BadPath",
            "BadPath",
            "read",
            "Missing",
            "Size",
            "Size"
        ],
        "`.` is dropped by the path parser, so replays/./a.json is replays/a.json"
    );
}

#[test]
fn the_users_message_names_the_fault_but_no_path() {
    let dir = Dir::new("messages");
    let d = Some(dir.0.as_path());
    for (r, needle) in [
        (row("replays/gone.json", 8), "is missing"),
        (row("../x", 8), "outside the data directory"),
    ] {
        let fault = read_file(d, &r).unwrap_err();
        let public = fault.public("replay", r.id);
        assert!(
            public.contains(needle) && public.to_lowercase().contains("replay 9"),
            "{public}"
        );
        assert!(!public.contains(&*dir.0.to_string_lossy()), "{public}");
    }
    let damaged = FileFault::Damaged("x.json".into(), ReplayError::Version(2).to_string());
    assert!(damaged.public("replay", 9).contains("version 2"));
    assert_eq!(
        damaged.report(9).status(),
        StatusCode::INTERNAL_SERVER_ERROR
    );
}

#[test]
fn the_download_is_named_by_ids_and_the_episode() {
    assert_eq!(
        file_name(&row("x", 1)),
        "run-2-replay-9-step-150-episode-1-median-shielded.json"
    );
}

#[test]
fn the_script_drives_the_elements_the_pages_draw() {
    for id in [SLIDER_ID, READOUT_ID, STEPS_ID] {
        assert!(
            SCRIPT.contains(&format!("\"{id}\"")) || SCRIPT.contains(&format!("#{id} ")),
            "{id}"
        );
    }
    for class in [MARKER_CLASS, STEP_CLASS] {
        assert!(SCRIPT.contains(&format!(".{class}")), "{class}");
    }
    assert!(VIEW_CSP.contains("script-src 'self';") && !VIEW_CSP.contains("unsafe-eval"));
    assert!(
        !VIEW_CSP.contains("script-src 'self' "),
        "'self' and nothing more"
    );
}
