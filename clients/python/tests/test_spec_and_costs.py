import warnings

import gymnasium
import numpy as np
import pytest

from uspc_client import UspcError, env_spec_from_spaces
from uspc_client.envs import CostReader, extract_cost

Box = gymnasium.spaces.Box


def test_env_spec_from_box_spaces():
    obs = Box(-np.inf, np.inf, shape=(4, 7), dtype=np.float64)
    act = Box(np.array([-1.0, -2.0]), np.array([1.0, 0.5]), dtype=np.float64)
    spec = env_spec_from_spaces(obs, act, num_costs=1, cost_limits=[25.0], episode_len=500, name="X-v0")
    assert spec.obs_dim == 28
    assert list(spec.act_low) == [-1.0, -2.0]
    assert list(spec.act_high) == [1.0, 0.5]
    assert spec.num_costs == 1 and list(spec.cost_limits) == [25.0]
    assert spec.episode_len == 500 and spec.name == "X-v0"


def test_env_spec_scalar_cost_limit_applies_to_every_constraint():
    spec = env_spec_from_spaces(Box(-1, 1, (3,)), Box(-1, 1, (1,)), num_costs=2, cost_limits=5.0, episode_len=10)
    assert list(spec.cost_limits) == [5.0, 5.0]


@pytest.mark.parametrize(
    "obs, act, match",
    [
        (gymnasium.spaces.Discrete(3), Box(-1, 1, (1,)), "Box observation"),
        (Box(-1, 1, (3,)), gymnasium.spaces.Discrete(3), "Box action"),
        (Box(-1, 1, (3,)), Box(-np.inf, np.inf, (2,)), "bounded"),
        (Box(-1, 1, (3,)), Box(np.array([0.0, 1.0]), np.array([1.0, 1.0])), "low < high"),
    ],
)
def test_env_spec_rejects_unsupported_spaces(obs, act, match):
    with pytest.raises(UspcError, match=match):
        env_spec_from_spaces(obs, act, num_costs=1, cost_limits=[1.0], episode_len=10)


def test_env_spec_checks_cost_limits_and_episode_len():
    with pytest.raises(UspcError, match="2 cost limits"):
        env_spec_from_spaces(Box(-1, 1, (3,)), Box(-1, 1, (1,)), num_costs=1, cost_limits=[1.0, 2.0], episode_len=10)
    with pytest.raises(UspcError, match="episode_len"):
        env_spec_from_spaces(Box(-1, 1, (3,)), Box(-1, 1, (1,)), num_costs=1, cost_limits=[1.0], episode_len=None)


def test_extract_cost_safety_gymnasium_six_tuple():
    obs, reward, cost, term, trunc, info = extract_cost((np.zeros(3), 1.5, 0.25, False, True, {"cost": 9.0}))
    assert reward == 1.5 and cost == 0.25 and not term and trunc


def test_extract_cost_gymnasium_five_tuple_reads_info():
    _, _, cost, term, trunc, _ = extract_cost((np.zeros(3), 1.0, True, False, {"cost": 2.0}))
    assert cost == 2.0 and term and not trunc
    _, _, cost, _, _, _ = extract_cost((np.zeros(3), 1.0, False, False, {"hazard": 3.0}), cost_key="hazard")
    assert cost == 3.0
    _, _, cost, _, _, _ = extract_cost((np.zeros(3), 1.0, False, False, {}))
    assert cost is None


def test_extract_cost_rejects_other_tuples():
    with pytest.raises(ValueError, match="4-tuple"):
        extract_cost((1, 2, 3, 4))


def test_cost_reader_warns_once_and_counts_zero():
    reader = CostReader(num_costs=1, env_id="Pendulum-v1")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        values = [reader(None) for _ in range(5)]
    assert all(v.tolist() == [0.0] for v in values)
    assert len([w for w in caught if "reports no cost" in str(w.message)]) == 1
    assert reader(0.5).tolist() == [0.5]


def test_cost_reader_vector_costs():
    reader = CostReader(num_costs=2)
    assert reader([1.0, 2.0]).tolist() == [1.0, 2.0]
    with pytest.raises(ValueError, match="constraints"):
        reader([1.0, 2.0, 3.0])
