use std::path::PathBuf;

use super::*;
use uspc_store::NewMedia;

/// A fresh directory under the system's temporary directory (removed on drop).
struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Dir {
        let p = std::env::temp_dir().join(format!("uspc-web-media-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        Dir(p)
    }

    fn path(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[test]
fn ids_and_the_mp4_suffix_are_parsed_strictly() {
    assert_eq!(parse_wanted("7").unwrap(), Wanted::View(7));
    assert_eq!(parse_wanted("7.mp4").unwrap(), Wanted::File(7));
    for bad in [
        "",
        ".mp4",
        "x",
        "7.json",
        "-1",
        "7.mp4.mp4",
        "99999999999999999999",
    ] {
        assert!(
            matches!(parse_wanted(bad), Err(DashboardError::BadRequest(_))),
            "{bad:?}"
        );
    }
}

fn row(path: &str, bytes: u64) -> MediaRow {
    MediaRow {
        id: 3,
        created_ms: 0,
        media: NewMedia {
            run_id: 1,
            worker_id: "w0".into(),
            round_env_step: 10,
            model_version: 1,
            episode: 0,
            content_type: "video/mp4".into(),
            steps: 5,
            reward: 0.0,
            cost: 0.0,
            path: path.into(),
            bytes,
        },
    }
}

#[test]
fn a_file_is_served_only_when_it_matches_its_row() {
    let dir = Dir::new("files");
    let good = b"\0\0\0\x10ftypisom\0\0\0\0rest";
    std::fs::write(dir.path().join("v.mp4"), good).unwrap();
    std::fs::write(dir.path().join("bad.mp4"), b"\0\0\0\x10moovisom").unwrap();
    let opened = file::open(Some(dir.path()), &row("v.mp4", good.len() as u64)).unwrap();
    assert_eq!(opened.len, good.len() as u64);
    assert_eq!(opened.read(4, 7).unwrap(), b"ftyp");
    let faults = [
        (None, row("v.mp4", good.len() as u64), "no data directory"),
        (
            Some(dir.path()),
            row("../v.mp4", 1),
            "outside the data directory",
        ),
        (
            Some(dir.path()),
            row("/etc/passwd", 1),
            "outside the data directory",
        ),
        (Some(dir.path()), row("gone.mp4", 1), "is missing"),
        (
            Some(dir.path()),
            row("v.mp4", 3),
            "damaged: 20 bytes where 3",
        ),
        (Some(dir.path()), row("bad.mp4", 12), "not an MP4"),
    ];
    for (d, r, says) in faults {
        let fault = file::open(d, &r).err().expect("refused");
        let public = fault.public("video", 3);
        assert!(public.contains(says), "{public}");
        assert!(
            !public.contains(&*dir.path().to_string_lossy()),
            "no path: {public}"
        );
    }
}
