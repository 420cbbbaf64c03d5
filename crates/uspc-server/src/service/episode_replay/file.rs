//! The replay file: one JSON object per kept episode (the format `docs/guide.md` describes and
//! the dashboard serves), at `replays/run-<id>/<round>-<episode>-<pick>[-shielded].json` under
//! the data directory, written whole or not at all through the data directory's `Fs`.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use crate::proto;
use crate::service::durable::DataDir;
use uspc_store::ReplayPick;
use uspc_wal::vfs::{write_atomically, Fs};

/// Layout version of the file.
pub const VERSION: u32 = 1;

/// The file's path relative to the data directory.
pub fn relative_path(
    run_id: i64,
    round_env_step: u64,
    episode: u64,
    pick: ReplayPick,
    shielded: bool,
) -> String {
    let tail = if shielded { "-shielded" } else { "" };
    format!(
        "replays/run-{run_id}/{round_env_step}-{episode}-{}{tail}.json",
        pick.as_str()
    )
}

/// What the file says about its run.
pub struct RunFacts<'a> {
    /// The run's name.
    pub name: &'a str,
    /// The run's first cost limit.
    pub cost_limit: f64,
    /// The run's action size.
    pub act_dim: usize,
}

#[derive(Serialize)]
struct ReplayFile<'a> {
    version: u32,
    run: &'a str,
    task: &'a str,
    round_env_step: u64,
    model_version: u64,
    episode: u64,
    pick: &'static str,
    shielded: bool,
    cost_limit: f64,
    scene: Scene<'a>,
    frame_names: &'a [String],
    frames: Vec<&'a [f32]>,
    actions: Vec<&'a [f32]>,
    rewards: &'a [f32],
    costs: &'a [f32],
}

#[derive(Serialize)]
struct Scene<'a> {
    kind: &'a str,
    values: BTreeMap<&'a str, f64>,
    circles: Vec<Circle<'a>>,
}

#[derive(Serialize)]
struct Circle<'a> {
    role: &'a str,
    x: f64,
    y: f64,
    r: f64,
}

/// Rows of `width` values (a width of 0, an action-less task, gives empty rows).
fn rows(xs: &[f32], width: usize, n: usize) -> Vec<&[f32]> {
    if width == 0 {
        return vec![&[]; n];
    }
    xs.chunks(width).collect()
}

/// The file's bytes for a checked upload.
pub fn encode(
    up: &proto::ReplayUpload,
    run: &RunFacts<'_>,
    pick: ReplayPick,
) -> serde_json::Result<Vec<u8>> {
    let default_scene = proto::ReplayScene::default();
    let scene = up.scene.as_ref().unwrap_or(&default_scene);
    let steps = up.rewards.len();
    let file = ReplayFile {
        version: VERSION,
        run: run.name,
        task: &scene.kind,
        round_env_step: up.round_env_step,
        model_version: up.model_version,
        episode: up.episode,
        pick: pick.as_str(),
        shielded: up.shielded,
        cost_limit: run.cost_limit,
        scene: Scene {
            kind: &scene.kind,
            values: scene.values.iter().map(|(k, v)| (k.as_str(), *v)).collect(),
            circles: scene
                .circles
                .iter()
                .map(|c| Circle {
                    role: &c.role,
                    x: c.x,
                    y: c.y,
                    r: c.r,
                })
                .collect(),
        },
        frame_names: &up.frame_names,
        frames: rows(&up.frames, up.frame_names.len(), steps + 1),
        actions: rows(&up.actions, run.act_dim, steps),
        rewards: &up.rewards,
        costs: &up.costs,
    };
    serde_json::to_vec(&file)
}

/// Writes `bytes` at `rel` (blocking): a temporary file beside it, flushed, renamed and the
/// directory flushed, after the directories a first file creates are made durable too.
pub fn write(dir: &DataDir, rel: &str, bytes: &[u8]) -> std::io::Result<()> {
    let path = dir.file(rel);
    if let Some(parent) = path.parent() {
        ensure_dir(&*dir.fs, &dir.path, parent)?;
    }
    write_atomically(&*dir.fs, &path, bytes)
}

/// Creates `dir` (under `root`) if missing and flushes each parent whose entries changed.
fn ensure_dir(fs: &dyn Fs, root: &Path, dir: &Path) -> std::io::Result<()> {
    if fs.exists(dir)? {
        return Ok(());
    }
    let mut missing = Vec::new();
    let mut d = dir;
    while d != root && !fs.exists(d)? {
        missing.push(d);
        match d.parent() {
            Some(p) => d = p,
            None => break,
        }
    }
    fs.create_dir_all(dir)?;
    for created in missing {
        if let Some(parent) = created.parent() {
            fs.sync_dir(parent)?;
        }
    }
    Ok(())
}

/// Removes the files of pruned replays (blocking); a failure is logged, not returned: the
/// rows are gone, so the files are only space.
pub fn remove(dir: &DataDir, rels: &[String]) {
    let mut dirs = Vec::new();
    for rel in rels {
        let path = dir.file(rel);
        match dir.fs.remove(&path) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(err) => {
                tracing::warn!(path = %path.display(), %err, "could not remove a pruned replay");
            }
        }
        if let Some(parent) = path.parent() {
            if !dirs.contains(&parent.to_path_buf()) {
                dirs.push(parent.to_path_buf());
            }
        }
    }
    for d in dirs {
        if let Err(err) = dir.fs.sync_dir(&d) {
            tracing::warn!(dir = %d.display(), %err, "could not flush a replay directory");
        }
    }
}
