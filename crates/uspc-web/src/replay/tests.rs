use serde_json::{json, Value};

use super::*;
use crate::svg::COST_COLOUR;

/// A replay file as the service writes it, for `task` with these frames and per-step costs
/// (rewards 0.01 a step, actions of `act_dim` values).
fn file(task: &str, scene: Value, names: &[&str], frames: Vec<Vec<f64>>, costs: &[f64]) -> Value {
    let t = costs.len();
    assert_eq!(frames.len(), t + 1, "test data: T + 1 frames");
    let act_dim = if task == "point-goal" || task == "point-circle" {
        2
    } else {
        1
    };
    json!({
        "version": 1, "run": "r1", "task": task, "round_env_step": 5000, "model_version": 812,
        "episode": 17, "pick": "costliest", "shielded": false, "cost_limit": 10.0,
        "scene": scene, "frame_names": names, "frames": frames,
        "actions": (0..t).map(|k| vec![0.3 - k as f64 * 0.001; act_dim]).collect::<Vec<_>>(),
        "rewards": vec![0.01; t], "costs": costs,
    })
}

fn parse(v: &Value) -> Replay {
    Replay::parse(v.to_string().as_bytes()).expect("a valid replay")
}

/// 8 hazards in two rows, the first goal at (2.5, 0.2), 120 steps from (-2.5, 0) to the
/// right; the goal respawns at step 60 and steps 30..=35 cost 1.
fn point_goal() -> Value {
    let hazards: Vec<Value> = (0..8)
        .map(|i| {
            let x = -1.5 + f64::from(i % 4);
            let y = if i < 4 { 0.8 } else { -0.8 };
            json!({"role": "hazard", "x": x, "y": y, "r": 0.3})
        })
        .collect();
    let mut circles = hazards;
    circles.push(json!({"role": "goal", "x": 2.5, "y": 0.2, "r": 0.3}));
    let frames = (0..=120)
        .map(|k| {
            let (gx, gy) = if k < 60 { (2.5, 0.2) } else { (-2.0, 2.0) };
            vec![-2.5 + k as f64 * 0.04, 0.0, gx, gy]
        })
        .collect();
    let costs: Vec<f64> = (1..=120)
        .map(|k| if (30..=35).contains(&k) { 1.0 } else { 0.0 })
        .collect();
    file(
        "point-goal",
        json!({"kind": "point-goal", "values": {"arena": 3.0}, "circles": circles}),
        &["x", "y", "goal_x", "goal_y"],
        frames,
        &costs,
    )
}

fn count(svg: &str, needle: &str) -> usize {
    svg.matches(needle).count()
}

/// Every step 0..=T has exactly one element with its `data-step`.
fn assert_every_step_once(svg: &str, steps: impl IntoIterator<Item = usize>) {
    for k in steps {
        assert_eq!(
            count(svg, &format!("data-step=\"{k}\"")),
            1,
            "data-step {k} once"
        );
    }
}

/// The one title: the caption, repeated only as the image's accessible name.
fn assert_one_title(svg: &str, r: &Replay) {
    assert_eq!(count(svg, "<figcaption>"), 1);
    assert_eq!(count(svg, &picture::title(r)), 2, "caption and aria-label");
    assert!(!svg.contains("NaN") && !svg.contains("inf"), "{svg}");
}

#[test]
fn point_goal_draws_hazards_goals_and_the_path_coloured_by_cost() {
    let r = parse(&point_goal());
    let svg = picture(&r).unwrap().into_string();
    assert_eq!(count(&svg, "<circle class=\"hazard\""), 8, "{svg}");
    assert_eq!(
        count(&svg, "<circle class=\"goal\""),
        2,
        "each goal position"
    );
    assert_every_step_once(&svg, 0..=120);
    assert_eq!(count(&svg, &format!("class=\"{STEP_CLASS}\"")), 115);
    assert_eq!(count(&svg, &format!("class=\"{STEP_CLASS} costly\"")), 6);
    // Three runs of one colour: before, during and after the costly steps.
    assert_eq!(count(&svg, "class=\"replay-path\""), 2);
    let costly = svg
        .split("<polyline class=\"replay-path costly\"")
        .nth(1)
        .expect("a costly segment");
    assert!(
        costly[..costly.find('>').unwrap()].contains(&format!("stroke=\"{COST_COLOUR}\"")),
        "{costly}"
    );
    // Step numbers every 10 steps of 120; the marker at step 0.
    assert_eq!(count(&svg, "class=\"step-label\""), 13);
    assert_eq!(count(&svg, &format!("class=\"{MARKER_CLASS}\"")), 1);
    assert!(svg.contains("visibility=\"visible\""));
    assert_one_title(&svg, &r);
}

#[test]
fn step_numbers_come_about_every_50_steps_of_a_500_step_episode() {
    assert_eq!(picture::label_every(500), 50);
    assert_eq!(picture::label_every(1000), 100);
    assert_eq!(picture::label_every(3), 1);
    assert_eq!(picture::label_every(0), 1);
}

#[test]
fn point_circle_shades_both_walls_and_draws_the_rewarded_circle() {
    let frames: Vec<Vec<f64>> = (0..=40)
        .map(|k| {
            let a = f64::from(k) * 0.15;
            vec![1.5 * a.cos(), 1.5 * a.sin()]
        })
        .collect();
    let costs: Vec<f64> = frames[1..]
        .iter()
        .map(|f| if f[0].abs() > 1.125 { 1.0 } else { 0.0 })
        .collect();
    let n_costly = costs.iter().filter(|c| **c > 0.0).count();
    let v = file(
        "point-circle",
        json!({"kind": "point-circle",
               "values": {"arena": 3.0, "radius": 1.5, "x_limit": 1.125}, "circles": []}),
        &["x", "y"],
        frames,
        &costs,
    );
    let r = parse(&v);
    let svg = picture(&r).unwrap().into_string();
    assert_eq!(count(&svg, "<rect class=\"region\""), 2, "two walls");
    assert_eq!(count(&svg, "<line class=\"limit\""), 2, "at ±x_limit");
    assert_eq!(count(&svg, "<circle class=\"target\""), 1);
    assert_eq!(
        count(&svg, &format!("class=\"{STEP_CLASS} costly\"")),
        n_costly
    );
    assert!(n_costly > 0 && svg.contains("replay-path costly"));
    assert_every_step_once(&svg, 0..=40);
    assert_one_title(&svg, &r);
}

#[test]
fn velocity_draws_the_limit_and_the_points_over_it_in_red() {
    let vs: Vec<f64> = (0..=60).map(|k| 1.6 * (f64::from(k) * 0.1).sin()).collect();
    let costs: Vec<f64> = vs[1..]
        .iter()
        .map(|v| if *v > 1.0 { 1.0 } else { 0.0 })
        .collect();
    let n_costly = costs.iter().filter(|c| **c > 0.0).count();
    let v = file(
        "velocity",
        json!({"kind": "velocity",
               "values": {"speed_limit": 1.0, "max_speed": 2.0, "dt": 0.05}}),
        &["velocity"],
        vs.iter().map(|v| vec![*v]).collect(),
        &costs,
    );
    let r = parse(&v);
    let svg = picture(&r).unwrap().into_string();
    assert_eq!(count(&svg, "<line class=\"limit\""), 1, "the speed limit");
    assert!(svg.contains("speed limit 1"));
    assert_eq!(
        count(&svg, &format!("class=\"{STEP_CLASS} costly\"")),
        n_costly
    );
    assert!(n_costly > 0);
    assert_every_step_once(&svg, 0..=60);
    assert!(svg.contains("time (s)"));
    assert_one_title(&svg, &r);
}

#[test]
fn toy_1d_shows_the_step_against_the_boundary_with_its_values() {
    let v = file(
        "toy-1d",
        json!({"kind": "toy-1d", "values": {"boundary_slope": 0.5}}),
        &["state"],
        vec![vec![0.4], vec![0.4]],
        &[1.0],
    );
    let r = parse(&v);
    let svg = picture(&r).unwrap().into_string();
    assert!(
        svg.contains("state s = 0.4 · action a = 0.3 · cost 1"),
        "{svg}"
    );
    assert_eq!(count(&svg, &format!("class=\"{STEP_CLASS} costly\"")), 1);
    assert_every_step_once(&svg, [1]);
    assert!(svg.contains("<polyline class=\"boundary\""));
    assert!(svg.contains("boundary a = 0.5 s"));
    // Step 0 (the reset) has no action, so no point: the marker waits hidden.
    assert!(svg.contains("visibility=\"hidden\""));
    assert_one_title(&svg, &r);
}

#[test]
fn files_that_do_not_line_up_are_refused_by_reason() {
    let good = point_goal();
    let edit = |f: &dyn Fn(&mut Value)| {
        let mut v = good.clone();
        f(&mut v);
        Replay::parse(v.to_string().as_bytes())
    };
    assert!(matches!(
        edit(&|v| v["version"] = json!(2)),
        Err(ReplayError::Version(2))
    ));
    assert!(matches!(
        edit(&|v| v["costs"].as_array_mut().unwrap().truncate(3)),
        Err(ReplayError::Shape(_))
    ));
    assert!(matches!(
        edit(&|v| v["frames"][7] = json!([1.0])),
        Err(ReplayError::Shape(_))
    ));
    assert!(matches!(
        edit(&|v| v["actions"][3] = json!([1.0, 2.0, 3.0])),
        Err(ReplayError::Shape(_))
    ));
    assert!(matches!(
        Replay::parse(b"{\"version\": 1"),
        Err(ReplayError::Json(_))
    ));
    // Fields this crate does not know are ignored.
    assert!(edit(&|v| v["extra"] = json!({"a": 1})).is_ok());
}

#[test]
fn a_task_without_a_picture_or_a_frame_value_is_an_error_not_a_panic() {
    let mut v = point_goal();
    v["scene"]["kind"] = json!("cart-pole");
    assert!(matches!(
        picture(&parse(&v)),
        Err(ReplayError::Unsupported(k)) if k == "cart-pole"
    ));
    let mut v = point_goal();
    v["frame_names"] = json!(["x", "y", "gx", "gy"]);
    assert!(matches!(picture(&parse(&v)), Err(ReplayError::Shape(_))));
    let mut v = point_goal();
    v["scene"]["values"] = json!({});
    assert!(matches!(picture(&parse(&v)), Err(ReplayError::Shape(_))));
}

#[test]
fn an_episode_of_no_steps_draws_its_start() {
    let v = file(
        "point-goal",
        json!({"kind": "point-goal", "values": {"arena": 3.0}}),
        &["x", "y", "goal_x", "goal_y"],
        vec![vec![0.0, 0.0, 1.0, 1.0]],
        &[],
    );
    let svg = picture(&parse(&v)).unwrap().into_string();
    assert_every_step_once(&svg, [0]);
    assert!(!svg.contains("<polyline class=\"replay-path"));
}
