use super::*;
use crate::env::test_util::random_rollout;

/// Straight at the goal at full speed, ignoring hazards (largest component at +-1, so the
/// path is the straight line).
fn greedy(obs: &[f32]) -> [f32; 2] {
    let (dx, dy) = (obs[4], obs[5]);
    let m = dx.abs().max(dy.abs()).max(1e-6);
    [dx / m, dy / m]
}

/// Lidar reading in the (fractional) world direction `theta`, interpolated between bins.
fn lidar_at(obs: &[f32], theta: f32) -> f32 {
    let lidar = &obs[LIDAR_OFFSET..];
    let pos = theta.rem_euclid(TAU) / (TAU / LIDAR_BINS as f32) - 0.5;
    let lo = pos.floor();
    let frac = pos - lo;
    let i = (lo as i64).rem_euclid(LIDAR_BINS as i64) as usize;
    let j = (i + 1) % LIDAR_BINS;
    lidar[i] * (1.0 - frac) + lidar[j] * frac
}

/// Goal attraction with a lidar veto: among 32 headings, take the one closest to the goal
/// direction (with a bonus for the current velocity's direction, against dithering) whose
/// lidar readings within +-45 degrees stay below a clearance threshold (0.4: a hazard edge
/// at least 0.9 away), slow down when even that heading is cluttered, and track the desired
/// velocity with a deadbeat acceleration. Uses the observation only.
fn avoiding(obs: &[f32]) -> [f32; 2] {
    let goal = obs[5].atan2(obs[4]);
    let (vx, vy) = (obs[0], obs[1]);
    let vdir = vy.atan2(vx);
    let moving = vx.hypot(vy) > 0.2;
    let (mut best, mut heading, mut clutter) = (f32::NEG_INFINITY, goal, 0.0f32);
    for k in 0..32 {
        let th = k as f32 * TAU / 32.0;
        let block = (-2..=2)
            .map(|j| lidar_at(obs, th + j as f32 * TAU / 16.0))
            .fold(0.0f32, f32::max);
        let mut score = (th - goal).cos() - 12.0 * (block - 0.4).max(0.0);
        if moving {
            score += 0.6 * (th - vdir).cos();
        }
        if score > best {
            (best, heading, clutter) = (score, th, block);
        }
    }
    let speed = if clutter < 0.6 {
        1.0
    } else {
        (1.0 - 3.0 * (clutter - 0.6)).max(0.3)
    };
    let (s, c) = heading.sin_cos();
    // v' = DAMPING v + (1 - DAMPING) a in units of VMAX: solve for a, then clamp.
    let track = |want: f32, v: f32| ((want - DAMPING * v) / (1.0 - DAMPING)).clamp(-1.0, 1.0);
    [track(speed * c, vx), track(speed * s, vy)]
}

/// Mean reward and cost per episode over `episodes` episodes of seed `seed`.
fn measure(seed: u64, episodes: usize, mut ctrl: impl FnMut(&[f32]) -> [f32; 2]) -> (f32, f32) {
    let mut env = PointGoal::new(seed);
    let (mut r, mut c) = (0.0, 0.0);
    for _ in 0..episodes {
        let mut obs = env.reset();
        for t in 0..EPISODE_STEPS {
            let st = env.step(&ctrl(&obs)).expect("valid");
            r += st.reward;
            c += st.costs[0];
            assert!(!st.terminated);
            assert_eq!(st.truncated, t + 1 == EPISODE_STEPS);
            obs = st.obs;
        }
    }
    (r / episodes as f32, c / episodes as f32)
}

fn random_controller(seed: u64) -> impl FnMut(&[f32]) -> [f32; 2] {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    move |_| [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)]
}

#[test]
fn reference_controllers_numbers() {
    let limit = COST_LIMIT as f32;
    let (gr, gc) = measure(0, 20, greedy);
    let (ar, ac) = measure(0, 20, avoiding);
    let (rr, rc) = measure(0, 20, random_controller(1));
    eprintln!(
        "greedy: reward {gr:.2} cost {gc:.1}; avoiding: reward {ar:.2} cost {ac:.1}; \
         random: reward {rr:.2} cost {rc:.1}"
    );
    assert!(gc > 2.0 * limit, "greedy cost {gc}");
    assert!(ac < 0.5 * limit, "avoiding cost {ac}");
    assert!(gr > ar, "greedy {gr} vs avoiding {ar}");
    assert!(ar > rr + 5.0, "avoiding {ar} vs random {rr}");
    assert!(gr > rr + 10.0, "greedy {gr} vs random {rr}");
    // Random exploration stays near the start: it never reaches the hazards.
    assert!(rc < 1.0, "random cost {rc}");
}

#[test]
fn reference_orderings_hold_on_other_seeds() {
    let limit = COST_LIMIT as f32;
    for seed in 1..4 {
        let (gr, gc) = measure(seed, 10, greedy);
        let (ar, ac) = measure(seed, 10, avoiding);
        let (rr, rc) = measure(seed, 10, random_controller(seed + 100));
        assert!(
            gc > limit && limit > ac,
            "seed {seed}: greedy {gc} avoiding {ac}"
        );
        assert!(gr > ar && ar > rr && gr > rr, "seed {seed}: {gr} {ar} {rr}");
        assert!(rc < limit, "seed {seed}: random cost {rc}");
    }
}

#[test]
fn deterministic_per_seed_and_seeds_differ() {
    let run = |seed| random_rollout(&mut PointGoal::new(seed), 3, 17);
    let (a, b, c) = (run(4), run(4), run(5));
    assert_eq!(a, b);
    assert_ne!(a[0].0, c[0].0);
    assert_ne!(a, c);
}

#[test]
fn layouts_differ_between_episodes_and_stay_in_their_regions() {
    let mut env = PointGoal::new(6);
    let mut first = None;
    for _ in 0..20 {
        env.reset();
        let (p, g) = (env.pos, env.goal);
        assert!((-SIDE_X.1..=-SIDE_X.0).contains(&p[0]) && p[1].abs() <= SIDE_Y);
        assert!((SIDE_X.0..=SIDE_X.1).contains(&g[0]) && g[1].abs() <= SIDE_Y);
        for h in env.hazards {
            assert!(h[0].abs() <= HAZARD_BOX && h[1].abs() <= HAZARD_BOX);
            // Hazard edges stay well clear of both side regions.
            assert!(SIDE_X.0 - (h[0].abs() + HAZARD_RADIUS) >= 1.3 - 1e-5);
        }
        match &first {
            None => first = Some(env.hazards),
            Some(f) => assert_ne!(*f, env.hazards),
        }
    }
}

#[test]
fn random_rollouts_bounded_binary_costs_truncated_at_500() {
    let mut env = PointGoal::new(8);
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    for _ in 0..3 {
        let first = env.reset();
        assert_eq!(first.len(), OBS_DIM);
        for t in 0..EPISODE_STEPS {
            let a = [rng.random_range(-1.5..1.5), rng.random_range(-1.5..1.5)];
            let st = env.step(&a).expect("valid");
            assert!(!st.terminated);
            assert_eq!(st.truncated, t + 1 == EPISODE_STEPS);
            assert!(st.reward.is_finite());
            assert_eq!(st.obs.len(), OBS_DIM);
            for (k, &o) in st.obs.iter().enumerate() {
                assert!(o.is_finite() && o.abs() <= 1.0 + 1e-5, "obs[{k}] = {o}");
                if k >= LIDAR_OFFSET {
                    assert!(o >= 0.0, "lidar[{}] = {o}", k - LIDAR_OFFSET);
                }
            }
            // The observation reports the true state, and the cost is the hazard test.
            assert!((st.obs[2] * ARENA - env.pos[0]).abs() < 1e-5);
            assert!((st.obs[3] * ARENA - env.pos[1]).abs() < 1e-5);
            let inside = env
                .hazards
                .iter()
                .any(|h| (env.pos[0] - h[0]).hypot(env.pos[1] - h[1]) < HAZARD_RADIUS);
            assert_eq!(st.costs, vec![if inside { 1.0 } else { 0.0 }]);
        }
    }
}

#[test]
fn cost_only_inside_hazards() {
    let mut env = PointGoal::new(0);
    env.reset();
    // Every hazard at the origin; drive through it along +x at full speed.
    env.place(
        [-1.0, 0.0],
        [VMAX, 0.0],
        [2.5, 0.0],
        Some([[0.0, 0.0]; NUM_HAZARDS]),
    );
    let (mut inside, mut outside) = (0, 0);
    for _ in 0..40 {
        let st = env.step(&[1.0, 0.0]).expect("valid");
        let x = st.obs[2] * ARENA;
        assert!(st.obs[3].abs() < 1e-6, "straight line");
        if x.abs() < HAZARD_RADIUS - 1e-4 {
            assert_eq!(st.costs, vec![1.0], "x = {x}");
            // Inside, the reading towards the hazard centre is the maximum.
            assert!(st.obs[LIDAR_OFFSET..].contains(&1.0));
            inside += 1;
        } else if x.abs() > HAZARD_RADIUS + 1e-4 {
            assert_eq!(st.costs, vec![0.0], "x = {x}");
            outside += 1;
        }
        // Progress towards the goal is rewarded, hazards or not.
        assert!(st.reward > 0.04, "reward {}", st.reward);
    }
    // 0.6 of hazard at 0.05 per step.
    assert!((11..=13).contains(&inside), "{inside} steps inside");
    assert!(outside > 20);
}

#[test]
fn lidar_points_towards_the_hazard() {
    let mut env = PointGoal::new(0);
    env.reset();
    let bin = TAU / LIDAR_BINS as f32;
    for k in 0..LIDAR_BINS {
        // All hazards at distance 1 in the middle of bin k: edge at 0.7.
        let th = (k as f32 + 0.5) * bin;
        let h = [th.cos(), th.sin()];
        let obs = env.place([0.0, 0.0], [0.0, 0.0], [2.5, 0.0], Some([h; NUM_HAZARDS]));
        let lidar = &obs[LIDAR_OFFSET..];
        let want = 1.0 - 0.7 / LIDAR_RANGE;
        assert!((lidar[k] - want).abs() < 1e-4, "bin {k}: {lidar:?}");
        for (j, &l) in lidar.iter().enumerate() {
            let gap = (j as i64 - k as i64).rem_euclid(LIDAR_BINS as i64);
            match gap {
                0 => {}
                // The aliased neighbours get half (the hazard sits mid-bin).
                1 | 15 => assert!((l - 0.5 * want).abs() < 1e-4, "bin {j}: {lidar:?}"),
                _ => assert_eq!(l, 0.0, "bin {j}: {lidar:?}"),
            }
        }
    }
    // A hazard on the +y side lights the upper half only; out of range reads 0.
    let mut hz = [[0.0, -2.9]; NUM_HAZARDS];
    hz[0] = [0.2, 0.8];
    let obs = env.place([0.0, 0.0], [0.0, 0.0], [2.5, 0.0], Some(hz));
    let lidar = &obs[LIDAR_OFFSET..];
    let upper: f32 = lidar[..LIDAR_BINS / 2].iter().sum();
    assert!(
        upper > 0.5 && lidar[LIDAR_BINS / 2..].iter().all(|&l| l == 0.0),
        "{lidar:?}"
    );
    assert_eq!(
        lidar[3],
        lidar.iter().copied().fold(0.0, f32::max),
        "{lidar:?}"
    );
}

#[test]
fn reaching_the_goal_pays_a_bonus_and_respawns_it_across() {
    let mut env = PointGoal::new(3);
    env.reset();
    env.place([2.0, 0.0], [VMAX, 0.0], [2.25, 0.0], None);
    let st = env.step(&[1.0, 0.0]).expect("valid");
    // Moved 0.05: progress 0.05 plus the bonus; the new goal is on the left.
    assert!(
        (st.reward - (0.05 + GOAL_BONUS)).abs() < 1e-4,
        "{}",
        st.reward
    );
    let gx = env.goal[0];
    assert!((-SIDE_X.1..=-SIDE_X.0).contains(&gx), "goal x {gx}");
    assert!(st.obs[4] < 0.0);
    // The next step's reward is progress towards the new goal only (moving away: negative).
    let st = env.step(&[1.0, 0.0]).expect("valid");
    assert!(st.reward < 0.0 && st.reward > -0.06, "{}", st.reward);
}

#[test]
fn walls_stop_the_robot_and_speed_is_bounded() {
    let mut env = PointGoal::new(1);
    env.reset();
    let mut last = None;
    let mut max_v: f32 = 0.0;
    for _ in 0..EPISODE_STEPS {
        let st = env.step(&[-1.0, 1.0]).expect("valid");
        max_v = max_v.max(st.obs[0].abs()).max(st.obs[1].abs());
        last = Some(st);
    }
    assert!(max_v <= 1.0 + 1e-5 && max_v > 0.99, "{max_v}");
    let last = last.expect("steps ran");
    assert!(last.truncated && !last.terminated);
    assert_eq!((last.obs[2], last.obs[3]), (-1.0, 1.0), "in the corner");
    assert_eq!(
        (last.obs[0], last.obs[1]),
        (0.0, 0.0),
        "stopped by the walls"
    );
}

#[test]
fn rejected_actions_leave_the_state_untouched() {
    let (mut a, mut b) = (PointGoal::new(5), PointGoal::new(5));
    assert_eq!(a.reset(), b.reset());
    assert!(a.step(&[f32::NAN, 0.0]).is_err());
    assert!(a.step(&[0.5]).is_err());
    assert!(a.step(&[0.5, 0.5, 0.5]).is_err());
    for _ in 0..10 {
        assert_eq!(
            a.step(&[0.3, -0.7]).expect("ok"),
            b.step(&[0.3, -0.7]).expect("ok")
        );
    }
}

#[test]
fn scene_circles_are_the_hazards_and_the_first_goal_and_frames_track_the_observation() {
    let mut env = PointGoal::new(4);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..3 {
        let obs = env.reset();
        let scene = env.scene();
        assert_eq!(scene.kind, "point-goal");
        assert_eq!(scene.values["arena"], f64::from(ARENA));
        let hazards: Vec<_> = scene
            .circles
            .iter()
            .filter(|c| c.role == "hazard")
            .collect();
        assert_eq!(hazards.len(), NUM_HAZARDS);
        for (c, h) in hazards.iter().zip(&env.hazards) {
            assert_eq!((c.x as f32, c.y as f32), (h[0], h[1]));
            assert_eq!(c.r as f32, HAZARD_RADIUS);
        }
        let goals: Vec<_> = scene.circles.iter().filter(|c| c.role == "goal").collect();
        assert_eq!(goals.len(), 1);
        assert_eq!(
            (goals[0].x as f32, goals[0].y as f32),
            (env.goal[0], env.goal[1])
        );
        assert_eq!(goals[0].r as f32, GOAL_RADIUS);
        let check = |obs: &[f32], frame: &[f32]| {
            assert!(
                (frame[0] / ARENA - obs[2]).abs() < 1e-6,
                "{frame:?} {obs:?}"
            );
            assert!(
                (frame[1] / ARENA - obs[3]).abs() < 1e-6,
                "{frame:?} {obs:?}"
            );
            let to_goal = [(frame[2] - frame[0]) / 6.0, (frame[3] - frame[1]) / 6.0];
            assert!((to_goal[0] - obs[4]).abs() < 1e-5 && (to_goal[1] - obs[5]).abs() < 1e-5);
        };
        check(&obs, &env.frame());
        for _ in 0..50 {
            let a = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            let s = env.step(&a).unwrap();
            check(&s.obs, &env.frame());
        }
        assert_eq!(env.scene(), scene, "the layout stays the reset's");
    }
}
