//! Checkpoints written by an earlier build still load: the fixtures were saved before the
//! core's modules were reorganised (issue 10) by `write_fixtures` below, and must restore with
//! every tensor (names, shapes, bytes) intact and keep training.

use std::collections::BTreeMap;

use safetensors::SafeTensors;
use uspc_core::agent::Agent;
use uspc_core::config::{Algorithm, Config};
use uspc_core::replay::Batch;

use crate::common::{filled_buffer, tiny_spec};

/// (file, algorithm, updates done when saved).
const FIXTURES: [(&str, Algorithm, u64); 2] = [
    ("uspc-td3lag.safetensors", Algorithm::UspcTd3Lag, 4),
    ("uspc-cvpo.safetensors", Algorithm::UspcCvpo, 4),
];

fn fixture_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/core/fixtures")
}

/// Small networks, so a fixture is a few kilobytes.
fn fixture_config() -> Config {
    let mut c = Config::for_env("point-circle");
    c.seed = 17;
    c.td3.hidden = vec![8, 8];
    c.cvpo.hidden = vec![8, 8];
    c.cvpo.samples = 4;
    c.uspc.ssn_hidden = vec![8, 8];
    c.uspc.ensemble_size = 2;
    c.uspc.k_loc = 2;
    c.uspc.k_glob = 2;
    c.lagrange.lr = 0.1;
    c
}

fn train(agent: &mut Agent, updates: u64, seed: u64) {
    let mut buf = filled_buffer(&tiny_spec(1), 64, seed);
    let mut b = Batch::new(buf.dims(), 16);
    for i in 0..updates {
        agent.record_episode_costs(&[i as f64 + 4.0]).unwrap();
        agent.sample(&mut buf, &mut b).unwrap();
        agent.update(&b).unwrap();
    }
}

/// Every tensor of a checkpoint: name -> (shape, little-endian bytes).
fn tensors(bytes: &[u8]) -> BTreeMap<String, (Vec<usize>, Vec<u8>)> {
    SafeTensors::deserialize(bytes)
        .unwrap()
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, (v.shape().to_vec(), v.data().to_vec())))
        .collect()
}

#[test]
fn checkpoints_saved_before_the_layout_change_restore_every_tensor_and_train_on() {
    assert_eq!(uspc_core::checkpoint::FORMAT, "uspc-learner-v1");
    for (file, algo, updates) in FIXTURES {
        let saved = std::fs::read(fixture_dir().join(file)).unwrap();
        let mut agent =
            Agent::from_checkpoint(&saved).unwrap_or_else(|e| panic!("{file}: does not load: {e}"));
        assert_eq!(agent.algorithm(), algo, "{file}");
        assert_eq!(agent.updates(), updates, "{file}");
        let (old, new) = (tensors(&saved), tensors(&agent.to_checkpoint().unwrap()));
        assert_eq!(
            old.keys().collect::<Vec<_>>(),
            new.keys().collect::<Vec<_>>(),
            "{file}: tensor names changed"
        );
        for (name, t) in &old {
            assert!(&new[name] == t, "{file}: {name} changed on restore");
        }
        train(&mut agent, 2, 2);
        assert_eq!(agent.updates(), updates + 2, "{file}");
        let mut act = vec![0f32; 2];
        agent
            .policy_snapshot()
            .unwrap()
            .act(&[0.1, -0.2, 0.3], &mut act)
            .unwrap();
        assert!(act.iter().all(|a| a.is_finite()), "{file}: {act:?}");
    }
}

/// Rewrites the fixtures. Only for a deliberate format change (with a new `FORMAT` tag): the
/// point of the fixtures is that they come from an older build.
#[test]
#[ignore = "writes tests/core/fixtures; run by hand"]
fn write_fixtures() {
    std::fs::create_dir_all(fixture_dir()).unwrap();
    for (file, algo, updates) in FIXTURES {
        let mut agent = Agent::new(algo, fixture_config(), tiny_spec(1)).unwrap();
        train(&mut agent, updates, 1);
        std::fs::write(fixture_dir().join(file), agent.to_checkpoint().unwrap()).unwrap();
    }
}
