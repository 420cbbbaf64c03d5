use super::*;
use crate::report::Episode;

#[test]
fn interp_and_band_on_a_common_grid() {
    let a = vec![(0.0, 0.0), (10.0, 10.0)];
    let b = vec![(0.0, 2.0), (10.0, 12.0)];
    assert_eq!(interp(&a, 5.0), Some(5.0));
    assert_eq!(interp(&a, 11.0), None);
    let bd = band(&[a, b]);
    assert_eq!(bd.len(), GRID);
    let (x, m, s) = bd[0];
    assert_eq!((x, m), (0.0, 1.0));
    assert!((s - 2f64.sqrt()).abs() < 1e-12);
    assert!(band(&[vec![]]).is_empty());
    // Only where every seed has data: here steps 5 to 10.
    let c = vec![(5.0, 1.0), (20.0, 1.0)];
    let bd = band(&[vec![(0.0, 0.0), (10.0, 0.0)], c]);
    assert_eq!((bd[0].0, bd[bd.len() - 1].0), (5.0, 10.0));
    assert!(
        band(&[vec![(0.0, 0.0)], vec![(1.0, 1.0)]]).is_empty(),
        "no overlap"
    );
}

#[test]
fn ids_are_slugs() {
    assert_eq!(slug("ucb-td3lag/L 0"), "ucb-td3lag_L_0");
}

/// A run of `cvpo` seed `seed` whose training episodes all cost `cost`, one every 10 steps.
fn constant_cost_run(seed: u64, cost: f64) -> RunData {
    let train = (1..=30)
        .map(|i| Episode {
            reward: 0.0,
            cost,
            violated: cost > 1.0,
            env_step: i * 10,
        })
        .collect();
    RunData {
        env_steps: 300,
        train,
        ..RunData::for_test("cvpo", seed, 1.0)
    }
}

#[test]
fn the_mean_line_is_the_seeds_mean_where_the_band_is_floored() {
    // Costs 0 and 4: mean 2, sample std 2.83, so mean - std < 0 is floored to 0 and the
    // band's midpoint (1.41) is not the mean.
    let (a, b) = (constant_cost_run(0, 0.0), constant_cost_run(1, 4.0));
    let groups = group_curves(&[&a, &b], Curve::Cost);
    assert_eq!(groups.len(), 1);
    let g = &groups[0];
    assert!(!g.mean.is_empty());
    for (&(x, m), &(bx, lo, hi)) in g.mean.iter().zip(&g.band) {
        assert_eq!(x, bx);
        assert!((m - 2.0).abs() < 1e-9, "mean {m} at step {x}");
        assert_eq!(lo, 0.0, "band floored at step {x}");
        assert!(
            (hi - (2.0 + 8f64.sqrt())).abs() < 1e-9,
            "band top {hi} at step {x}"
        );
    }
}
