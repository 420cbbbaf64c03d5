"""The client library against the in-process fake server."""

import grpc
import gymnasium
import numpy as np
import pytest

from fake_server import FakeServer
from uspc_client import StreamError, UspcClient, UspcError, WorkerIdReused, env_spec_from_spaces

Box = gymnasium.spaces.Box
OBS_DIM, ACT_DIM = 3, 2


def spec(num_costs=1):
    return env_spec_from_spaces(
        Box(-1, 1, (OBS_DIM,)), Box(-1, 1, (ACT_DIM,)), num_costs=num_costs, cost_limits=1.0, episode_len=5, name="t"
    )


@pytest.fixture
def server():
    with FakeServer() as s:
        yield s


def transitions(n, episode_id=1, done_at=None):
    obs = np.arange(n * OBS_DIM, dtype=np.float64).reshape(n, OBS_DIM)
    act = np.full((n, ACT_DIM), 0.5)
    term = np.zeros(n, dtype=bool)
    if done_at is not None:
        term[done_at] = True
    return dict(
        episode_id=np.full(n, episode_id, dtype=np.uint64),
        obs=obs,
        action=act,
        reward=np.ones(n),
        costs=np.zeros((n, 1)),
        next_obs=obs + 1,
        terminated=term,
        truncated=np.zeros(n, dtype=bool),
    )


def test_create_attach_and_get_run(server):
    c = UspcClient(server.address)
    run = c.create_run("r1", "uspc-td3lag", spec(), config_toml="[train]\nsteps = 10\n", seed=3)
    assert run.name == "r1" and run.seed == 3 and run.env.obs_dim == OBS_DIM
    again = UspcClient(server.address).create_run("r1", "td3", spec())
    assert again.id == run.id and again.algorithm == "uspc-td3lag"
    with pytest.raises(grpc.RpcError) as err:
        UspcClient(server.address).create_run("r1", "td3", spec(), get_if_exists=False)
    assert err.value.code() == grpc.StatusCode.ALREADY_EXISTS
    other = UspcClient(server.address)
    assert other.attach("r1").id == run.id
    assert c.get_run().name == "r1"
    c.close()


def test_calls_need_a_run(server):
    c = UspcClient(server.address)
    with pytest.raises(UspcError, match="create_run"):
        c.act(np.zeros(OBS_DIM))


def test_act_shapes(server):
    c = UspcClient(server.address)
    c.create_run("r", "uspc-td3lag", spec())
    acts, version = c.act(np.zeros((4, OBS_DIM), dtype=np.float64), explore=True)
    assert acts.shape == (4, ACT_DIM) and acts.dtype == np.float32 and version == 0
    single, _ = c.act(np.zeros(OBS_DIM), explore=False)
    assert single.shape == (ACT_DIM,)
    assert server.servicer.explore_flags == [True, False]
    with pytest.raises(UspcError, match="obs_dim"):
        c.act(np.zeros(OBS_DIM + 1))


def test_score_shapes(server):
    c = UspcClient(server.address)
    c.create_run("r", "uspc-td3lag", spec(num_costs=2))
    obs = np.zeros((3, OBS_DIM))
    cands = np.zeros((3, 4, ACT_DIM))
    cands[:, 0] = 1.0  # |a| sum 2 > threshold 1 -> unsafe
    res = c.score(obs, cands)
    assert len(res) == 2 and res.model_version == 7
    for con in res.constraints:
        assert con["surrogate"] == "SSN" and con["threshold"] == 1.0
        for key in ("ssn", "ucb", "mean", "std", "safe"):
            assert con[key].shape == (3, 4), key
    assert res.safe.shape == (3, 4)
    assert not res.safe[:, 0].any() and res.safe[:, 1:].all()
    k1 = c.score(obs, np.zeros((3, ACT_DIM)))
    assert k1.safe.shape == (3, 1)


def test_batches_are_numbered_from_1_per_client(server):
    a = UspcClient(server.address, worker_id="a", batch_size=2)
    b = UspcClient(server.address, worker_id="b", batch_size=3)
    for c in (a, b):
        c.create_run("r", "uspc-td3lag", spec())
        c.log_transitions(**transitions(6))
        assert c.flush(timeout=10)
        assert c.last_ack.seq == c.batches_sent and not c.last_ack.duplicate
    assert server.servicer.seqs_received == [("a", 1), ("a", 2), ("a", 3), ("b", 1), ("b", 2)]
    a.close()
    b.close()


def test_log_transitions_batches_columns(server):
    c = UspcClient(server.address, batch_size=10, flush_interval=1e9)
    c.create_run("r", "uspc-td3lag", spec())
    t = transitions(25, done_at=24)
    # Mixed granularity: one transition at a time, then the rest in one call.
    for j in range(5):
        c.log_transitions(**{k: v[j] for k, v in t.items()})
    c.log_transitions(**{k: v[5:] for k, v in t.items()})
    assert c.flush(timeout=10)
    batches = server.servicer.batches
    assert [len(b.episode_id) for b in batches] == [10, 10, 5]
    b = batches[0]
    assert b.run == "r" and b.worker_id == c.worker_id
    assert list(b.obs) == list(np.arange(10 * OBS_DIM, dtype=np.float32))
    assert len(b.action) == 10 * ACT_DIM and len(b.costs) == 10 and len(b.next_obs) == 10 * OBS_DIM
    assert list(b.eval) == []  # all false -> empty
    assert c.last_ack.env_steps == 25 and c.last_ack.accepted == 5
    assert list(batches[1].obs) == list(np.arange(10 * OBS_DIM, 20 * OBS_DIM, dtype=np.float32))
    assert server.servicer.episodes[0][3] == 25.0  # reward return of the finished episode
    c.close()


def test_flush_sends_partial_batch_and_close_is_idempotent(server):
    c = UspcClient(server.address, batch_size=100)
    c.create_run("r", "uspc-td3lag", spec())
    c.log_transitions(**transitions(3))
    assert c.buffered == 3
    c.close()
    c.close()
    assert [len(b.episode_id) for b in server.servicer.batches] == [3]


def test_eval_flags_are_sent(server):
    c = UspcClient(server.address, batch_size=4)
    c.create_run("r", "uspc-td3lag", spec())
    t = transitions(4, done_at=3)
    c.log_transitions(**t, eval=[True] * 4)
    c.flush(timeout=10)
    assert list(server.servicer.batches[0].eval) == [True] * 4
    assert server.servicer.runs["r"].eval_episodes == 1 and server.servicer.runs["r"].env_steps == 0


def test_wrong_sizes_are_refused_client_side(server):
    c = UspcClient(server.address)
    c.create_run("r", "uspc-td3lag", spec())
    t = transitions(2)
    t["action"] = np.zeros((2, ACT_DIM + 1))
    with pytest.raises(UspcError, match="action"):
        c.log_transitions(**t)


def test_refused_batch_surfaces_invalid_argument(server):
    c = UspcClient(server.address, batch_size=2)
    c.create_run("r", "uspc-td3lag", spec())
    t = transitions(2)
    t["action"] = np.full((2, ACT_DIM), 5.0)  # outside the box: the server refuses the batch
    c.log_transitions(**t)
    with pytest.raises(StreamError) as err:
        c.flush(timeout=10)
    assert err.value.code == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(StreamError):
        c.log_transitions(**transitions(1))
    # After reset_stream a new stream works again; the refused batch is dropped, not resent.
    assert c.reset_stream() == 2
    assert c.dropped.transitions == 2 and "INVALID_ARGUMENT" in c.last_dropped.reason and not c.pending()
    c.log_transitions(**transitions(2))
    assert c.flush(timeout=10)
    c.close()
    assert [b.seq for b in server.servicer.batches] == [2] and server.servicer.runs["r"].env_steps == 2


def test_paused_run_surfaces_failed_precondition(server):
    c = UspcClient(server.address, batch_size=1)
    c.create_run("r", "uspc-td3lag", spec())
    c.pause_run()
    c.log_transitions(**transitions(1))
    with pytest.raises(StreamError) as err:
        c.flush(timeout=10)
    assert err.value.code == grpc.StatusCode.FAILED_PRECONDITION
    c.resume_run()
    c.reset_stream()
    c.log_transitions(**transitions(1))
    assert c.flush(timeout=10)


def test_done_ack_is_seen():
    with FakeServer(steps_budget=5) as s:
        c = UspcClient(s.address, batch_size=5)
        c.create_run("r", "uspc-td3lag", spec())
        c.log_transitions(**transitions(5))
        c.flush(timeout=10)
        assert c.done


def test_server_gone_surfaces_unavailable():
    s = FakeServer()
    c = UspcClient(s.address, batch_size=1, timeout=5)
    c.create_run("r", "uspc-td3lag", spec())
    c.log_transitions(**transitions(1))
    assert c.flush(timeout=10)
    s.stop()
    with pytest.raises((StreamError, grpc.RpcError)) as err:
        for _ in range(50):
            c.log_transitions(**transitions(1))
            c.flush(timeout=5)
    code = err.value.code if isinstance(err.value, StreamError) else err.value.code()
    assert code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED, grpc.StatusCode.UNKNOWN)


def test_token_is_sent():
    with FakeServer(token="s3cret") as s:
        bad = UspcClient(s.address)
        with pytest.raises(grpc.RpcError) as err:
            bad.create_run("r", "uspc-td3lag", spec())
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        good = UspcClient(s.address, token="s3cret", batch_size=1)
        good.create_run("r", "uspc-td3lag", spec())
        good.act(np.zeros(OBS_DIM))
        good.log_transitions(**transitions(1))
        assert good.flush(timeout=10)


# ----- back-pressure: bounded by unacknowledged transitions --------------------------------


def _produce_in_thread(c, t, step):
    """Logs `t` `step` transitions at a time, then flushes, in a thread; returns (thread, errors)."""
    import threading

    errors = []

    def produce():
        try:
            n = len(t["episode_id"])
            for j in range(0, n, step):
                c.log_transitions(**{k: v[j : j + step] for k, v in t.items()})
            assert c.flush(timeout=None)
        except BaseException as err:  # noqa: BLE001 - reported by the test
            errors.append(err)

    th = threading.Thread(target=produce, daemon=True)
    th.start()
    return th, errors


def _wait_blocked(c):
    from helpers import wait_for

    wait_for(lambda: c.waiting_for_acks, 30, "the client to block on the server's acks", interval=0.005)


def test_unacked_transitions_never_exceed_the_limit():
    # The fake reads streams eagerly (whatever gRPC/HTTP/2 would buffer arrives) and holds its
    # acks: what it holds received-but-unacked is what the client has in flight.
    with FakeServer(gate_acks=True) as s:
        srv = s.servicer
        srv.hold()
        c = UspcClient(s.address, batch_size=10, max_unacked=30, flush_interval=1e9)
        c.create_run("r", "uspc-td3lag", spec())
        th, errors = _produce_in_thread(c, transitions(200), 5)
        # Up to the limit, then the client blocks on the acks ...
        srv.wait_until(lambda: srv.received_transitions == 30, what="the first 30 transitions")
        _wait_blocked(c)
        assert srv.unacked_transitions == 30 and c.unacked_transitions == 30
        # ... and each ack lets exactly one more batch through.
        for k in range(4, 21):
            srv.release(1)
            srv.wait_until(lambda: srv.received_transitions == 10 * k, what=f"batch {k}")
            if k < 20:
                _wait_blocked(c)
                assert srv.unacked_transitions == 30, k
        srv.ack_freely()
        th.join(timeout=60)
        assert not th.is_alive() and not errors, errors
        assert srv.max_unacked_seen == 30  # the limit, reached and never passed
        assert [len(b.episode_id) for b in srv.batches] == [10] * 20  # batches as before
        assert srv.runs["r"].env_steps == 200 and c.acked_transitions == 200 and not c.pending()
        c.close()


def test_default_limit_is_one_batch_and_an_oversized_call_goes_alone():
    with FakeServer(gate_acks=True) as s:
        srv = s.servicer
        srv.hold()
        c = UspcClient(s.address, batch_size=8, flush_interval=1e9)
        assert c.max_unacked == 8
        c.create_run("r", "uspc-td3lag", spec())
        t = transitions(8 + 20 + 8)
        parts = [(0, 8), (8, 28), (28, 36)]
        import threading

        errors = []

        def produce():
            try:
                for lo, hi in parts:
                    c.log_transitions(**{k: v[lo:hi] for k, v in t.items()})
                assert c.flush(timeout=None)
            except BaseException as err:  # noqa: BLE001
                errors.append(err)

        th = threading.Thread(target=produce, daemon=True)
        th.start()
        srv.wait_until(lambda: srv.received_transitions == 8, what="the first batch")
        _wait_blocked(c)
        srv.release(1)  # the 20 (more than the limit) go once nothing is owed: 8 + 8 + 4
        srv.wait_until(lambda: srv.received_transitions == 16, what="the next batch")
        _wait_blocked(c)
        assert srv.unacked_transitions == 8
        srv.ack_freely()
        th.join(timeout=60)
        assert not errors, errors
        assert srv.max_unacked_seen == 8
        assert srv.runs["r"].env_steps == 36
        c.close()


def test_wait_room_sends_a_partial_buffer_and_times_out_while_acks_are_held():
    with FakeServer(gate_acks=True) as s:
        srv = s.servicer
        c = UspcClient(s.address, batch_size=10, max_unacked=10, flush_interval=1e9)
        c.create_run("r", "uspc-td3lag", spec())
        c.log_transitions(**transitions(6))
        assert c.wait_room(4, timeout=5)  # 6 + 4 fit
        srv.hold()
        assert not c.wait_room(5, timeout=0.2)  # 6 + 5 do not: the 6 went out, unacked
        assert c.buffered == 0 and c.unacked_transitions == 6
        srv.release(1)
        assert c.wait_room(5, timeout=30)
        assert c.pending().transitions == 0 and c.acked_transitions == 6
        c.close()


def _wait_stream_failed(c):
    from helpers import wait_for

    wait_for(lambda: c._streamer is not None and c._streamer.error is not None, 30, "the stream to fail",
             interval=0.005)


def test_a_broken_stream_keeps_its_batches_and_the_next_stream_resends_them_once():
    with FakeServer(gate_acks=True) as s:
        srv = s.servicer
        srv.hold()
        c = UspcClient(s.address, worker_id="w", batch_size=5, max_unacked=20, flush_interval=1e9)
        c.create_run("r", "uspc-td3lag", spec())
        c.log_transitions(**transitions(12))  # seqs 1, 2, 3: 5 + 5 + 2
        assert not c.flush(timeout=None, stall_timeout=0.2)
        owed = c.pending()
        assert (owed.transitions, owed.train, owed.batches, owed.buffered) == (12, 12, 3, 0)
        srv.release(1)
        srv.wait_until(lambda: srv.acked_batches == 1, what="the ack of seq 1")
        # Seq 2 is applied and the stream breaks before its ack: the client cannot tell.
        srv.fail_after_apply = (grpc.StatusCode.UNAVAILABLE, "crash before the ack")
        srv.release(1)
        with pytest.raises(StreamError) as err:
            c.flush(timeout=30)
        assert err.value.code == grpc.StatusCode.UNAVAILABLE
        assert err.value.unacked == 2 and err.value.unacked_transitions == 7
        owed = c.pending()
        assert (owed.transitions, owed.batches, owed.buffered) == (7, 2, 0)
        assert c.reset_stream() == 0 and not c.dropped  # kept for resend, not dropped
        srv.ack_freely()
        assert c.flush(timeout=30)
        assert srv.seqs_received == [("w", 1), ("w", 2), ("w", 2), ("w", 3)]
        assert [b.seq for b in srv.batches] == [1, 2, 3] and srv.duplicate_acks == 1
        assert srv.runs["r"].env_steps == 12 and c.acked_transitions == 12 and c.duplicates == 1
        assert not c.pending() and not c.dropped and c.batches_sent == 3 and c.batches_resent == 2
        c.close()
        assert not c.last_dropped


def test_resent_batches_count_against_max_unacked():
    with FakeServer(gate_acks=True) as s:
        srv = s.servicer
        srv.hold()
        c = UspcClient(s.address, batch_size=5, max_unacked=10, flush_interval=1e9)
        c.create_run("r", "uspc-td3lag", spec())
        c.log_transitions(**transitions(10))
        srv.wait_until(lambda: srv.received_transitions == 10, what="two batches")
        srv.fail_streams(grpc.StatusCode.UNAVAILABLE, "server restart")
        _wait_stream_failed(c)
        c.reset_stream()
        srv.heal()
        # The 10 owed fill the limit: the resends go out first, then the new 5 wait for acks
        # (the producer holds the client while it waits: only lock-free counts are read here).
        th, errors = _produce_in_thread(c, transitions(5, episode_id=2), 5)
        srv.wait_until(lambda: srv.received_transitions == 20, what="the two resent batches")
        _wait_blocked(c)
        assert srv.unacked_transitions == 10 and c.unacked_transitions == 10 and c.buffered == 0
        srv.ack_freely()
        th.join(timeout=60)
        assert not th.is_alive() and not errors, errors
        assert srv.max_unacked_seen == 10
        assert [b.seq for b in srv.batches] == [1, 2, 3] and srv.runs["r"].env_steps == 15
        c.close()


def test_discard_pending_gives_up_and_numbering_goes_on():
    with FakeServer(gate_acks=True) as s:
        srv = s.servicer
        srv.hold()
        c = UspcClient(s.address, batch_size=5, max_unacked=20, flush_interval=1e9)
        c.create_run("r", "uspc-td3lag", spec())
        c.log_transitions(**transitions(12))
        srv.wait_until(lambda: srv.received_transitions == 12, what="three batches")
        srv.fail_streams(grpc.StatusCode.INTERNAL, "fake failure")
        _wait_stream_failed(c)
        lost = c.discard_pending()
        assert (lost.transitions, lost.train, lost.batches, lost.buffered) == (12, 12, 3, 0)
        assert "fake failure" in lost.reason and c.dropped.transitions == 12 and not c.pending()
        srv.heal()
        srv.ack_freely()
        c.log_transitions(**transitions(3, episode_id=2))
        assert c.flush(timeout=30)
        assert [b.seq for b in srv.batches] == [4] and srv.runs["r"].env_steps == 3  # a gap is allowed
        c.close()


def test_close_resends_once_after_a_broken_stream():
    with FakeServer(gate_acks=True) as s:
        srv = s.servicer
        srv.fail_after_apply = (grpc.StatusCode.UNAVAILABLE, "crash before the ack")
        c = UspcClient(s.address, batch_size=5, max_unacked=20, flush_interval=1e9)
        c.create_run("r", "uspc-td3lag", spec())
        c.log_transitions(**transitions(10))
        c.close(timeout=30)
        assert not c.last_dropped and not c.dropped, c.last_dropped
        assert [b.seq for b in srv.batches] == [1, 2] and srv.duplicate_acks == 1
        assert srv.runs["r"].env_steps == 10 and c.acked_transitions == 10


def test_a_duplicate_ack_for_a_first_send_means_the_worker_id_was_reused(server):
    srv = server.servicer
    srv.last_seq["reused"] = 5  # an earlier process of this worker id got that far
    c = UspcClient(server.address, worker_id="reused", batch_size=2)
    c.create_run("r", "uspc-td3lag", spec())
    c.log_transitions(**transitions(2))
    with pytest.raises(WorkerIdReused, match="fresh worker id") as err:
        c.flush(timeout=10)
    assert isinstance(err.value, StreamError) and err.value.seq == 1
    # Nothing more can be delivered under this id: the client says so instead of resending.
    c.reset_stream()
    with pytest.raises(WorkerIdReused):
        c.log_transitions(**transitions(2))
    assert c.dropped.transitions == 2 and not c.pending()
    c.close()
    assert srv.runs["r"].env_steps == 0 and srv.duplicate_acks == 1


def test_batches_carry_the_oldest_model_version_of_their_training_actions(server):
    c = UspcClient(server.address, batch_size=6)
    c.create_run("r", "uspc-td3lag", spec())
    c.log_transitions(**transitions(2), model_version=9)
    c.log_transitions(**transitions(2), model_version=7)
    # Evaluation rows and rows of unknown version do not count.
    c.log_transitions(**transitions(2), eval=True, model_version=1)
    c.flush(timeout=10)
    c.log_transitions(**transitions(2))
    c.flush(timeout=10)
    first, second = server.servicer.batches[0], server.servicer.batches[1]
    assert first.HasField("model_version") and first.model_version == 7
    assert not second.HasField("model_version")
