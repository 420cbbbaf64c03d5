//! The inference snapshot answers exactly what the learner itself would.

use uspc_core::agent::Agent;
use uspc_core::config::{Algorithm, SurrogateKind};

use crate::common::{batches, filled_buffer, tiny_config, tiny_spec};

fn close(a: &[f32], b: &[f32]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() <= 1e-4 * (1.0 + y.abs()), "{x} vs {y}");
    }
}

#[test]
fn snapshot_scores_and_acts_like_the_learner_for_every_algorithm() {
    for (_, algo) in Algorithm::ALL {
        if algo.is_on_policy() {
            // No cost heads to score with; its acting half is checked in algo::onpolicy::tests.
            continue;
        }
        let spec = tiny_spec(2);
        let mut agent = Agent::new(algo, tiny_config(5), spec.clone()).unwrap();
        let mut buf = filled_buffer(&spec, 400, 9);
        for mut b in batches(&mut buf, 32, 3) {
            agent.sample(&mut buf, &mut b).unwrap();
            agent.update(&b).unwrap();
        }
        let snap = agent.inference_snapshot().unwrap();
        assert_eq!(snap.version, agent.updates());
        assert_eq!(snap.heads.len(), 2);
        // 4 states with 3 candidate actions each; the learner gets the rows expanded.
        let (n, k) = (4usize, 3usize);
        let obs: Vec<f32> = (0..n * 3).map(|i| (i as f32 * 0.37).sin()).collect();
        let acts: Vec<f32> = (0..n * k * 2).map(|i| (i as f32 * 0.71).cos()).collect();
        let expanded: Vec<f32> = (0..n * k)
            .flat_map(|r| obs[(r / k) * 3..(r / k) * 3 + 3].to_vec())
            .collect();
        let want = agent.score(&expanded, &acts).unwrap();
        let got = snap.score(&obs, &acts, k).unwrap();
        for (g, w) in got.iter().zip(&want) {
            close(&g.mean, &w.mean);
            close(&g.std, &w.std);
            close(&g.ucb, &w.ucb);
            assert_eq!(g.ssn.is_some(), algo.surrogate() == SurrogateKind::Ssn);
            if let (Some(a), Some(b)) = (&g.ssn, &w.ssn) {
                close(a, b);
            }
            assert_eq!(g.threshold_q, w.threshold_q);
        }
        let mut a1 = vec![0f32; n * 2];
        let mut a2 = vec![0f32; n * 2];
        snap.policy.act(&obs, &mut a1).unwrap();
        agent.policy_snapshot().unwrap().act(&obs, &mut a2).unwrap();
        assert_eq!(a1, a2, "{}", algo.name());
        assert!(
            snap.score(&obs, &acts[1..], k).is_err(),
            "wrong sizes refused"
        );
        assert!(snap.score(&[], &[], 1).is_err());
    }
}
