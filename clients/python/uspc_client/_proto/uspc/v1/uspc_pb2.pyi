from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class RunStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    RUN_STATUS_UNSPECIFIED: _ClassVar[RunStatus]
    RUN_STATUS_RUNNING: _ClassVar[RunStatus]
    RUN_STATUS_PAUSED: _ClassVar[RunStatus]
    RUN_STATUS_STOPPED: _ClassVar[RunStatus]
    RUN_STATUS_FAILED: _ClassVar[RunStatus]

class Surrogate(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SURROGATE_UNSPECIFIED: _ClassVar[Surrogate]
    SURROGATE_CRITIC: _ClassVar[Surrogate]
    SURROGATE_UCB: _ClassVar[Surrogate]
    SURROGATE_SSN: _ClassVar[Surrogate]

class Prefer(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PREFER_UNSPECIFIED: _ClassVar[Prefer]
    PREFER_CLOSEST: _ClassVar[Prefer]
    PREFER_SAFEST: _ClassVar[Prefer]

class ReplayPick(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    REPLAY_PICK_UNSPECIFIED: _ClassVar[ReplayPick]
    REPLAY_PICK_COSTLIEST: _ClassVar[ReplayPick]
    REPLAY_PICK_MEDIAN: _ClassVar[ReplayPick]
RUN_STATUS_UNSPECIFIED: RunStatus
RUN_STATUS_RUNNING: RunStatus
RUN_STATUS_PAUSED: RunStatus
RUN_STATUS_STOPPED: RunStatus
RUN_STATUS_FAILED: RunStatus
SURROGATE_UNSPECIFIED: Surrogate
SURROGATE_CRITIC: Surrogate
SURROGATE_UCB: Surrogate
SURROGATE_SSN: Surrogate
PREFER_UNSPECIFIED: Prefer
PREFER_CLOSEST: Prefer
PREFER_SAFEST: Prefer
REPLAY_PICK_UNSPECIFIED: ReplayPick
REPLAY_PICK_COSTLIEST: ReplayPick
REPLAY_PICK_MEDIAN: ReplayPick

class RunRef(_message.Message):
    __slots__ = ("run",)
    RUN_FIELD_NUMBER: _ClassVar[int]
    run: str
    def __init__(self, run: _Optional[str] = ...) -> None: ...

class EnvSpec(_message.Message):
    __slots__ = ("name", "obs_dim", "act_low", "act_high", "num_costs", "cost_limits", "episode_len")
    NAME_FIELD_NUMBER: _ClassVar[int]
    OBS_DIM_FIELD_NUMBER: _ClassVar[int]
    ACT_LOW_FIELD_NUMBER: _ClassVar[int]
    ACT_HIGH_FIELD_NUMBER: _ClassVar[int]
    NUM_COSTS_FIELD_NUMBER: _ClassVar[int]
    COST_LIMITS_FIELD_NUMBER: _ClassVar[int]
    EPISODE_LEN_FIELD_NUMBER: _ClassVar[int]
    name: str
    obs_dim: int
    act_low: _containers.RepeatedScalarFieldContainer[float]
    act_high: _containers.RepeatedScalarFieldContainer[float]
    num_costs: int
    cost_limits: _containers.RepeatedScalarFieldContainer[float]
    episode_len: int
    def __init__(self, name: _Optional[str] = ..., obs_dim: _Optional[int] = ..., act_low: _Optional[_Iterable[float]] = ..., act_high: _Optional[_Iterable[float]] = ..., num_costs: _Optional[int] = ..., cost_limits: _Optional[_Iterable[float]] = ..., episode_len: _Optional[int] = ...) -> None: ...

class CreateRunRequest(_message.Message):
    __slots__ = ("name", "algorithm", "env", "config_toml", "seed", "get_if_exists", "preset")
    NAME_FIELD_NUMBER: _ClassVar[int]
    ALGORITHM_FIELD_NUMBER: _ClassVar[int]
    ENV_FIELD_NUMBER: _ClassVar[int]
    CONFIG_TOML_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    GET_IF_EXISTS_FIELD_NUMBER: _ClassVar[int]
    PRESET_FIELD_NUMBER: _ClassVar[int]
    name: str
    algorithm: str
    env: EnvSpec
    config_toml: str
    seed: int
    get_if_exists: bool
    preset: str
    def __init__(self, name: _Optional[str] = ..., algorithm: _Optional[str] = ..., env: _Optional[_Union[EnvSpec, _Mapping]] = ..., config_toml: _Optional[str] = ..., seed: _Optional[int] = ..., get_if_exists: _Optional[bool] = ..., preset: _Optional[str] = ...) -> None: ...

class Run(_message.Message):
    __slots__ = ("id", "name", "algorithm", "env", "config_toml", "seed", "status", "loaded", "env_steps", "updates", "episodes", "eval_episodes", "violation_rate", "eval_violation_rate", "mean_reward_last10", "mean_cost_last10", "lambdas", "replay_size", "created_ms", "last_checkpoint_ms", "error", "stale_transitions", "episode_replays", "episode_media")
    ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    ALGORITHM_FIELD_NUMBER: _ClassVar[int]
    ENV_FIELD_NUMBER: _ClassVar[int]
    CONFIG_TOML_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    LOADED_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    UPDATES_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    EVAL_EPISODES_FIELD_NUMBER: _ClassVar[int]
    VIOLATION_RATE_FIELD_NUMBER: _ClassVar[int]
    EVAL_VIOLATION_RATE_FIELD_NUMBER: _ClassVar[int]
    MEAN_REWARD_LAST10_FIELD_NUMBER: _ClassVar[int]
    MEAN_COST_LAST10_FIELD_NUMBER: _ClassVar[int]
    LAMBDAS_FIELD_NUMBER: _ClassVar[int]
    REPLAY_SIZE_FIELD_NUMBER: _ClassVar[int]
    CREATED_MS_FIELD_NUMBER: _ClassVar[int]
    LAST_CHECKPOINT_MS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    STALE_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    EPISODE_REPLAYS_FIELD_NUMBER: _ClassVar[int]
    EPISODE_MEDIA_FIELD_NUMBER: _ClassVar[int]
    id: int
    name: str
    algorithm: str
    env: EnvSpec
    config_toml: str
    seed: int
    status: RunStatus
    loaded: bool
    env_steps: int
    updates: int
    episodes: int
    eval_episodes: int
    violation_rate: float
    eval_violation_rate: float
    mean_reward_last10: float
    mean_cost_last10: float
    lambdas: _containers.RepeatedScalarFieldContainer[float]
    replay_size: int
    created_ms: int
    last_checkpoint_ms: int
    error: str
    stale_transitions: int
    episode_replays: int
    episode_media: int
    def __init__(self, id: _Optional[int] = ..., name: _Optional[str] = ..., algorithm: _Optional[str] = ..., env: _Optional[_Union[EnvSpec, _Mapping]] = ..., config_toml: _Optional[str] = ..., seed: _Optional[int] = ..., status: _Optional[_Union[RunStatus, str]] = ..., loaded: _Optional[bool] = ..., env_steps: _Optional[int] = ..., updates: _Optional[int] = ..., episodes: _Optional[int] = ..., eval_episodes: _Optional[int] = ..., violation_rate: _Optional[float] = ..., eval_violation_rate: _Optional[float] = ..., mean_reward_last10: _Optional[float] = ..., mean_cost_last10: _Optional[float] = ..., lambdas: _Optional[_Iterable[float]] = ..., replay_size: _Optional[int] = ..., created_ms: _Optional[int] = ..., last_checkpoint_ms: _Optional[int] = ..., error: _Optional[str] = ..., stale_transitions: _Optional[int] = ..., episode_replays: _Optional[int] = ..., episode_media: _Optional[int] = ...) -> None: ...

class ListRunsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListRunsResponse(_message.Message):
    __slots__ = ("runs",)
    RUNS_FIELD_NUMBER: _ClassVar[int]
    runs: _containers.RepeatedCompositeFieldContainer[Run]
    def __init__(self, runs: _Optional[_Iterable[_Union[Run, _Mapping]]] = ...) -> None: ...

class CheckpointInfo(_message.Message):
    __slots__ = ("id", "update_step", "env_step", "created_ms", "bytes", "replay_path")
    ID_FIELD_NUMBER: _ClassVar[int]
    UPDATE_STEP_FIELD_NUMBER: _ClassVar[int]
    ENV_STEP_FIELD_NUMBER: _ClassVar[int]
    CREATED_MS_FIELD_NUMBER: _ClassVar[int]
    BYTES_FIELD_NUMBER: _ClassVar[int]
    REPLAY_PATH_FIELD_NUMBER: _ClassVar[int]
    id: int
    update_step: int
    env_step: int
    created_ms: int
    bytes: int
    replay_path: str
    def __init__(self, id: _Optional[int] = ..., update_step: _Optional[int] = ..., env_step: _Optional[int] = ..., created_ms: _Optional[int] = ..., bytes: _Optional[int] = ..., replay_path: _Optional[str] = ...) -> None: ...

class ListCheckpointsResponse(_message.Message):
    __slots__ = ("checkpoints",)
    CHECKPOINTS_FIELD_NUMBER: _ClassVar[int]
    checkpoints: _containers.RepeatedCompositeFieldContainer[CheckpointInfo]
    def __init__(self, checkpoints: _Optional[_Iterable[_Union[CheckpointInfo, _Mapping]]] = ...) -> None: ...

class TransitionBatch(_message.Message):
    __slots__ = ("run", "worker_id", "episode_id", "obs", "action", "reward", "costs", "next_obs", "terminated", "truncated", "eval", "model_version", "shielded", "shield_modified", "shield_distance", "seq", "after_given_up")
    RUN_FIELD_NUMBER: _ClassVar[int]
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    COSTS_FIELD_NUMBER: _ClassVar[int]
    NEXT_OBS_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    EVAL_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    SHIELDED_FIELD_NUMBER: _ClassVar[int]
    SHIELD_MODIFIED_FIELD_NUMBER: _ClassVar[int]
    SHIELD_DISTANCE_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    AFTER_GIVEN_UP_FIELD_NUMBER: _ClassVar[int]
    run: str
    worker_id: str
    episode_id: _containers.RepeatedScalarFieldContainer[int]
    obs: _containers.RepeatedScalarFieldContainer[float]
    action: _containers.RepeatedScalarFieldContainer[float]
    reward: _containers.RepeatedScalarFieldContainer[float]
    costs: _containers.RepeatedScalarFieldContainer[float]
    next_obs: _containers.RepeatedScalarFieldContainer[float]
    terminated: _containers.RepeatedScalarFieldContainer[bool]
    truncated: _containers.RepeatedScalarFieldContainer[bool]
    eval: _containers.RepeatedScalarFieldContainer[bool]
    model_version: int
    shielded: _containers.RepeatedScalarFieldContainer[bool]
    shield_modified: _containers.RepeatedScalarFieldContainer[bool]
    shield_distance: _containers.RepeatedScalarFieldContainer[float]
    seq: int
    after_given_up: bool
    def __init__(self, run: _Optional[str] = ..., worker_id: _Optional[str] = ..., episode_id: _Optional[_Iterable[int]] = ..., obs: _Optional[_Iterable[float]] = ..., action: _Optional[_Iterable[float]] = ..., reward: _Optional[_Iterable[float]] = ..., costs: _Optional[_Iterable[float]] = ..., next_obs: _Optional[_Iterable[float]] = ..., terminated: _Optional[_Iterable[bool]] = ..., truncated: _Optional[_Iterable[bool]] = ..., eval: _Optional[_Iterable[bool]] = ..., model_version: _Optional[int] = ..., shielded: _Optional[_Iterable[bool]] = ..., shield_modified: _Optional[_Iterable[bool]] = ..., shield_distance: _Optional[_Iterable[float]] = ..., seq: _Optional[int] = ..., after_given_up: _Optional[bool] = ...) -> None: ...

class TransitionAck(_message.Message):
    __slots__ = ("accepted", "episodes_finished", "env_steps", "updates", "done", "duplicate", "seq")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FINISHED_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    UPDATES_FIELD_NUMBER: _ClassVar[int]
    DONE_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    accepted: int
    episodes_finished: int
    env_steps: int
    updates: int
    done: bool
    duplicate: bool
    seq: int
    def __init__(self, accepted: _Optional[int] = ..., episodes_finished: _Optional[int] = ..., env_steps: _Optional[int] = ..., updates: _Optional[int] = ..., done: _Optional[bool] = ..., duplicate: _Optional[bool] = ..., seq: _Optional[int] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("run", "obs", "explore")
    RUN_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    EXPLORE_FIELD_NUMBER: _ClassVar[int]
    run: str
    obs: _containers.RepeatedScalarFieldContainer[float]
    explore: bool
    def __init__(self, run: _Optional[str] = ..., obs: _Optional[_Iterable[float]] = ..., explore: _Optional[bool] = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("actions", "model_version")
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    actions: _containers.RepeatedScalarFieldContainer[float]
    model_version: int
    def __init__(self, actions: _Optional[_Iterable[float]] = ..., model_version: _Optional[int] = ...) -> None: ...

class ScoreRequest(_message.Message):
    __slots__ = ("run", "obs", "actions", "actions_per_obs")
    RUN_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_PER_OBS_FIELD_NUMBER: _ClassVar[int]
    run: str
    obs: _containers.RepeatedScalarFieldContainer[float]
    actions: _containers.RepeatedScalarFieldContainer[float]
    actions_per_obs: int
    def __init__(self, run: _Optional[str] = ..., obs: _Optional[_Iterable[float]] = ..., actions: _Optional[_Iterable[float]] = ..., actions_per_obs: _Optional[int] = ...) -> None: ...

class ConstraintScores(_message.Message):
    __slots__ = ("surrogate", "ssn", "ucb", "mean", "std", "threshold", "safe")
    SURROGATE_FIELD_NUMBER: _ClassVar[int]
    SSN_FIELD_NUMBER: _ClassVar[int]
    UCB_FIELD_NUMBER: _ClassVar[int]
    MEAN_FIELD_NUMBER: _ClassVar[int]
    STD_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    SAFE_FIELD_NUMBER: _ClassVar[int]
    surrogate: Surrogate
    ssn: _containers.RepeatedScalarFieldContainer[float]
    ucb: _containers.RepeatedScalarFieldContainer[float]
    mean: _containers.RepeatedScalarFieldContainer[float]
    std: _containers.RepeatedScalarFieldContainer[float]
    threshold: float
    safe: _containers.RepeatedScalarFieldContainer[bool]
    def __init__(self, surrogate: _Optional[_Union[Surrogate, str]] = ..., ssn: _Optional[_Iterable[float]] = ..., ucb: _Optional[_Iterable[float]] = ..., mean: _Optional[_Iterable[float]] = ..., std: _Optional[_Iterable[float]] = ..., threshold: _Optional[float] = ..., safe: _Optional[_Iterable[bool]] = ...) -> None: ...

class ScoreResponse(_message.Message):
    __slots__ = ("constraints", "safe", "model_version")
    CONSTRAINTS_FIELD_NUMBER: _ClassVar[int]
    SAFE_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    constraints: _containers.RepeatedCompositeFieldContainer[ConstraintScores]
    safe: _containers.RepeatedScalarFieldContainer[bool]
    model_version: int
    def __init__(self, constraints: _Optional[_Iterable[_Union[ConstraintScores, _Mapping]]] = ..., safe: _Optional[_Iterable[bool]] = ..., model_version: _Optional[int] = ...) -> None: ...

class FilterRequest(_message.Message):
    __slots__ = ("run", "obs", "actions", "margin", "candidates", "gradient_steps", "prefer")
    RUN_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    MARGIN_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    GRADIENT_STEPS_FIELD_NUMBER: _ClassVar[int]
    PREFER_FIELD_NUMBER: _ClassVar[int]
    run: str
    obs: _containers.RepeatedScalarFieldContainer[float]
    actions: _containers.RepeatedScalarFieldContainer[float]
    margin: float
    candidates: int
    gradient_steps: int
    prefer: Prefer
    def __init__(self, run: _Optional[str] = ..., obs: _Optional[_Iterable[float]] = ..., actions: _Optional[_Iterable[float]] = ..., margin: _Optional[float] = ..., candidates: _Optional[int] = ..., gradient_steps: _Optional[int] = ..., prefer: _Optional[_Union[Prefer, str]] = ...) -> None: ...

class FilterResponse(_message.Message):
    __slots__ = ("actions", "certified", "modified", "distance", "constraints", "model_version")
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    CERTIFIED_FIELD_NUMBER: _ClassVar[int]
    MODIFIED_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    CONSTRAINTS_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    actions: _containers.RepeatedScalarFieldContainer[float]
    certified: _containers.RepeatedScalarFieldContainer[bool]
    modified: _containers.RepeatedScalarFieldContainer[bool]
    distance: _containers.RepeatedScalarFieldContainer[float]
    constraints: _containers.RepeatedCompositeFieldContainer[ConstraintScores]
    model_version: int
    def __init__(self, actions: _Optional[_Iterable[float]] = ..., certified: _Optional[_Iterable[bool]] = ..., modified: _Optional[_Iterable[bool]] = ..., distance: _Optional[_Iterable[float]] = ..., constraints: _Optional[_Iterable[_Union[ConstraintScores, _Mapping]]] = ..., model_version: _Optional[int] = ...) -> None: ...

class WatchRunRequest(_message.Message):
    __slots__ = ("run", "interval_ms")
    RUN_FIELD_NUMBER: _ClassVar[int]
    INTERVAL_MS_FIELD_NUMBER: _ClassVar[int]
    run: str
    interval_ms: int
    def __init__(self, run: _Optional[str] = ..., interval_ms: _Optional[int] = ...) -> None: ...

class Progress(_message.Message):
    __slots__ = ("run", "status", "env_steps", "updates", "episodes", "eval_episodes", "violation_rate", "eval_violation_rate", "mean_reward_last10", "mean_cost_last10", "lambdas", "reward_loss", "actor_loss", "cost_loss", "ssn_loss", "mean_s", "replay_size", "env_steps_per_sec", "updates_per_sec", "eval_mean_reward", "eval_mean_cost", "policy_lag_mean", "policy_lag_max", "stale_transitions")
    RUN_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    UPDATES_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    EVAL_EPISODES_FIELD_NUMBER: _ClassVar[int]
    VIOLATION_RATE_FIELD_NUMBER: _ClassVar[int]
    EVAL_VIOLATION_RATE_FIELD_NUMBER: _ClassVar[int]
    MEAN_REWARD_LAST10_FIELD_NUMBER: _ClassVar[int]
    MEAN_COST_LAST10_FIELD_NUMBER: _ClassVar[int]
    LAMBDAS_FIELD_NUMBER: _ClassVar[int]
    REWARD_LOSS_FIELD_NUMBER: _ClassVar[int]
    ACTOR_LOSS_FIELD_NUMBER: _ClassVar[int]
    COST_LOSS_FIELD_NUMBER: _ClassVar[int]
    SSN_LOSS_FIELD_NUMBER: _ClassVar[int]
    MEAN_S_FIELD_NUMBER: _ClassVar[int]
    REPLAY_SIZE_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_PER_SEC_FIELD_NUMBER: _ClassVar[int]
    UPDATES_PER_SEC_FIELD_NUMBER: _ClassVar[int]
    EVAL_MEAN_REWARD_FIELD_NUMBER: _ClassVar[int]
    EVAL_MEAN_COST_FIELD_NUMBER: _ClassVar[int]
    POLICY_LAG_MEAN_FIELD_NUMBER: _ClassVar[int]
    POLICY_LAG_MAX_FIELD_NUMBER: _ClassVar[int]
    STALE_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    run: str
    status: RunStatus
    env_steps: int
    updates: int
    episodes: int
    eval_episodes: int
    violation_rate: float
    eval_violation_rate: float
    mean_reward_last10: float
    mean_cost_last10: float
    lambdas: _containers.RepeatedScalarFieldContainer[float]
    reward_loss: float
    actor_loss: float
    cost_loss: _containers.RepeatedScalarFieldContainer[float]
    ssn_loss: _containers.RepeatedScalarFieldContainer[float]
    mean_s: _containers.RepeatedScalarFieldContainer[float]
    replay_size: int
    env_steps_per_sec: float
    updates_per_sec: float
    eval_mean_reward: float
    eval_mean_cost: float
    policy_lag_mean: float
    policy_lag_max: int
    stale_transitions: int
    def __init__(self, run: _Optional[str] = ..., status: _Optional[_Union[RunStatus, str]] = ..., env_steps: _Optional[int] = ..., updates: _Optional[int] = ..., episodes: _Optional[int] = ..., eval_episodes: _Optional[int] = ..., violation_rate: _Optional[float] = ..., eval_violation_rate: _Optional[float] = ..., mean_reward_last10: _Optional[float] = ..., mean_cost_last10: _Optional[float] = ..., lambdas: _Optional[_Iterable[float]] = ..., reward_loss: _Optional[float] = ..., actor_loss: _Optional[float] = ..., cost_loss: _Optional[_Iterable[float]] = ..., ssn_loss: _Optional[_Iterable[float]] = ..., mean_s: _Optional[_Iterable[float]] = ..., replay_size: _Optional[int] = ..., env_steps_per_sec: _Optional[float] = ..., updates_per_sec: _Optional[float] = ..., eval_mean_reward: _Optional[float] = ..., eval_mean_cost: _Optional[float] = ..., policy_lag_mean: _Optional[float] = ..., policy_lag_max: _Optional[int] = ..., stale_transitions: _Optional[int] = ...) -> None: ...

class SceneCircle(_message.Message):
    __slots__ = ("role", "x", "y", "r")
    ROLE_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    R_FIELD_NUMBER: _ClassVar[int]
    role: str
    x: float
    y: float
    r: float
    def __init__(self, role: _Optional[str] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., r: _Optional[float] = ...) -> None: ...

class ReplayScene(_message.Message):
    __slots__ = ("kind", "values", "circles")
    class ValuesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    KIND_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    CIRCLES_FIELD_NUMBER: _ClassVar[int]
    kind: str
    values: _containers.ScalarMap[str, float]
    circles: _containers.RepeatedCompositeFieldContainer[SceneCircle]
    def __init__(self, kind: _Optional[str] = ..., values: _Optional[_Mapping[str, float]] = ..., circles: _Optional[_Iterable[_Union[SceneCircle, _Mapping]]] = ...) -> None: ...

class ReplayUpload(_message.Message):
    __slots__ = ("run", "worker_id", "round_env_step", "model_version", "episode", "pick", "shielded", "scene", "frame_names", "frames", "actions", "rewards", "costs")
    RUN_FIELD_NUMBER: _ClassVar[int]
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    ROUND_ENV_STEP_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    PICK_FIELD_NUMBER: _ClassVar[int]
    SHIELDED_FIELD_NUMBER: _ClassVar[int]
    SCENE_FIELD_NUMBER: _ClassVar[int]
    FRAME_NAMES_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    COSTS_FIELD_NUMBER: _ClassVar[int]
    run: str
    worker_id: str
    round_env_step: int
    model_version: int
    episode: int
    pick: ReplayPick
    shielded: bool
    scene: ReplayScene
    frame_names: _containers.RepeatedScalarFieldContainer[str]
    frames: _containers.RepeatedScalarFieldContainer[float]
    actions: _containers.RepeatedScalarFieldContainer[float]
    rewards: _containers.RepeatedScalarFieldContainer[float]
    costs: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, run: _Optional[str] = ..., worker_id: _Optional[str] = ..., round_env_step: _Optional[int] = ..., model_version: _Optional[int] = ..., episode: _Optional[int] = ..., pick: _Optional[_Union[ReplayPick, str]] = ..., shielded: _Optional[bool] = ..., scene: _Optional[_Union[ReplayScene, _Mapping]] = ..., frame_names: _Optional[_Iterable[str]] = ..., frames: _Optional[_Iterable[float]] = ..., actions: _Optional[_Iterable[float]] = ..., rewards: _Optional[_Iterable[float]] = ..., costs: _Optional[_Iterable[float]] = ...) -> None: ...

class ReplayInfo(_message.Message):
    __slots__ = ("id", "bytes", "duplicate")
    ID_FIELD_NUMBER: _ClassVar[int]
    BYTES_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    id: int
    bytes: int
    duplicate: bool
    def __init__(self, id: _Optional[int] = ..., bytes: _Optional[int] = ..., duplicate: _Optional[bool] = ...) -> None: ...

class MediaHeader(_message.Message):
    __slots__ = ("run", "worker_id", "round_env_step", "model_version", "episode", "content_type", "size", "reward", "cost", "steps")
    RUN_FIELD_NUMBER: _ClassVar[int]
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    ROUND_ENV_STEP_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    CONTENT_TYPE_FIELD_NUMBER: _ClassVar[int]
    SIZE_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    COST_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    run: str
    worker_id: str
    round_env_step: int
    model_version: int
    episode: int
    content_type: str
    size: int
    reward: float
    cost: float
    steps: int
    def __init__(self, run: _Optional[str] = ..., worker_id: _Optional[str] = ..., round_env_step: _Optional[int] = ..., model_version: _Optional[int] = ..., episode: _Optional[int] = ..., content_type: _Optional[str] = ..., size: _Optional[int] = ..., reward: _Optional[float] = ..., cost: _Optional[float] = ..., steps: _Optional[int] = ...) -> None: ...

class MediaChunk(_message.Message):
    __slots__ = ("header", "data")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    header: MediaHeader
    data: bytes
    def __init__(self, header: _Optional[_Union[MediaHeader, _Mapping]] = ..., data: _Optional[bytes] = ...) -> None: ...

class MediaInfo(_message.Message):
    __slots__ = ("id", "bytes", "duplicate")
    ID_FIELD_NUMBER: _ClassVar[int]
    BYTES_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    id: int
    bytes: int
    duplicate: bool
    def __init__(self, id: _Optional[int] = ..., bytes: _Optional[int] = ..., duplicate: _Optional[bool] = ...) -> None: ...
