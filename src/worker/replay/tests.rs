use uspc_core::env::make;

use super::*;

/// A case's name, its episodes' cost returns and the (costliest, median) indices it wants.
type PickCase<'a> = (&'a str, &'a [f64], Option<(usize, usize)>);

#[test]
fn costliest_is_the_first_maximum_and_median_the_stable_middle() {
    let cases: [PickCase; 6] = [
        ("none", &[], None),
        ("one", &[3.0], Some((0, 0))),
        ("two: the lower is the median", &[5.0, 1.0], Some((0, 1))),
        ("three", &[2.0, 9.0, 4.0], Some((1, 2))),
        ("ties: lowest index", &[7.0, 1.0, 7.0, 0.0], Some((0, 1))),
        ("all equal", &[0.0, 0.0, 0.0], Some((0, 1))),
    ];
    for (name, costs, want) in cases {
        assert_eq!(costliest_and_median(costs), want, "case {name}");
    }
}

/// A round of point-goal episodes whose per-step cost is `costs[i]` for `steps` steps.
fn round(shielded: bool, costs: &[f32], steps: usize) -> RoundTrace {
    let episodes = costs
        .iter()
        .enumerate()
        .map(|(i, &c)| {
            let mut env = make("point-goal", i as u64).unwrap();
            env.reset();
            let mut t = Trace::start(env.as_ref());
            for _ in 0..steps {
                let mut step = env.step(&[0.5, 0.0]).unwrap();
                step.costs = vec![c];
                t.record(env.as_ref(), &[0.5, 0.0], &step);
            }
            t
        })
        .collect();
    RoundTrace {
        shielded,
        model_version: 7,
        episodes,
    }
}

#[test]
fn a_compared_shield_keeps_the_shielded_run_of_the_unshielded_costliest() {
    use proto::ReplayPick::{Costliest, Median};
    let plain = round(false, &[0.0, 2.0, 1.0], 3);
    let shielded = round(true, &[5.0, 0.0, 0.0], 3);
    assert_eq!(
        choose(&[plain.clone(), shielded.clone()]),
        [(0, 1, Costliest), (0, 2, Median), (1, 1, Costliest)]
    );
    assert_eq!(choose(&[plain]), [(0, 1, Costliest), (0, 2, Median)]);
    assert_eq!(
        choose(std::slice::from_ref(&shielded)),
        // Sorted stably by cost, [15, 0, 0] is episodes 1, 2, 0: the middle one is 2.
        [(0, 0, Costliest), (0, 2, Median)]
    );
    assert!(choose(&[]).is_empty());
}

#[test]
fn uploads_carry_the_trace_in_the_shapes_the_server_checks() {
    let r = round(true, &[1.0, 0.0], 4);
    let origin = Origin {
        run: "r",
        worker_id: "w",
        round_env_step: 300,
    };
    let ups = uploads(&origin, &[r]);
    assert_eq!(ups.len(), 2);
    let up = &ups[0];
    assert_eq!((up.episode, up.shielded, up.model_version), (0, true, 7));
    assert_eq!(up.round_env_step, 300);
    assert_eq!(up.pick, proto::ReplayPick::Costliest as i32);
    assert_eq!(up.frame_names, ["x", "y", "goal_x", "goal_y"]);
    assert_eq!(up.frames.len(), 5 * 4);
    assert_eq!(up.actions.len(), 4 * 2);
    assert_eq!(up.rewards.len(), 4);
    assert_eq!(up.costs, [1.0; 4]);
    let scene = up.scene.as_ref().unwrap();
    assert_eq!(scene.kind, "point-goal");
    assert_eq!(scene.circles.len(), 9);
    assert_eq!(scene.values["arena"], 3.0);
}
