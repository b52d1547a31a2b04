"""Every kind of bad request against the real server: the code, a message that names what
was expected and what came, and a good client beside it that loses nothing."""
import grpc
import numpy as np
import pytest
from gymnasium import spaces

from reswm_client import AgentClient
from reswm_client._proto import agent_pb2 as pb

OBS = spaces.Box(0, 255, (64, 64, 3), np.uint8)
ACT = spaces.Box(-1.0, 1.0, (2,), np.float32)
FRAME = np.zeros(OBS.shape, np.uint8)
C = grpc.StatusCode


def _obs(shape=(64, 64, 3), data=None, floats=None):
    o = pb.Observation(shape=list(shape))
    if floats is not None:
        o.float_data.extend(floats)
    else:
        o.uint8_data = bytes(int(np.prod(shape))) if data is None else data
    return o


def _act(c, sid, obs):
    return c._stub.Act(pb.ActRequest(items=[pb.ActItem(session_id=sid, observation=obs)]))


def _observe(c, sid, reward=0.0, terminated=False, final=None):
    t = pb.Transition(session_id=sid, reward=reward, terminated=terminated)
    if final is not None:
        t.final_observation.CopyFrom(final)
    return c._stub.Observe(pb.ObserveRequest(transitions=[t]))


# Each case: (name, what it does to a fresh session `s` of client `c`, code, words in the message).
CASES = [
    ("wrong shape", lambda c, s: _act(c, s.id, _obs((32, 32, 3))), C.INVALID_ARGUMENT, ["[64, 64, 3]", "[32, 32, 3]"]),
    ("wrong dtype", lambda c, s: _act(c, s.id, _obs(floats=[0.0] * 12288)), C.INVALID_ARGUMENT, ["uint8", "float_data"]),
    ("wrong byte length", lambda c, s: _act(c, s.id, _obs(data=bytes(100))), C.INVALID_ARGUMENT, ["12288 bytes", "got 100"]),
    ("missing observation", lambda c, s: c._stub.Act(pb.ActRequest(items=[pb.ActItem(session_id=s.id)])),
     C.INVALID_ARGUMENT, ["items[0].observation is missing"]),
    ("empty Act", lambda c, s: c._stub.Act(pb.ActRequest()), C.INVALID_ARGUMENT, ["at least one item"]),
    ("empty Observe", lambda c, s: c._stub.Observe(pb.ObserveRequest()), C.INVALID_ARGUMENT, ["at least one transition"]),
    ("NaN reward", lambda c, s: (s.act(FRAME), _observe(c, s.id, reward=float("nan"))),
     C.INVALID_ARGUMENT, ["reward must be finite", "NaN"]),
    ("infinite reward", lambda c, s: (s.act(FRAME), _observe(c, s.id, reward=float("inf"))),
     C.INVALID_ARGUMENT, ["reward must be finite", "inf"]),
    ("huge finite reward", lambda c, s: (s.act(FRAME), _observe(c, s.id, reward=3e38)),
     C.INVALID_ARGUMENT, ["reward must be within ±1e6 (act.max_abs_value)", "3e38"]),
    ("episode end without its final observation", lambda c, s: (s.act(FRAME), _observe(c, s.id, terminated=True)),
     C.INVALID_ARGUMENT, ["final_observation"]),
    ("unknown session", lambda c, s: _act(c, 987654321, _obs()), C.NOT_FOUND, ["987654321"]),
    ("closed session", lambda c, s: (s.close(), _act(c, s.id, _obs())), C.NOT_FOUND, ["no open session"]),
    ("Observe before Act", lambda c, s: _observe(c, s.id), C.FAILED_PRECONDITION, ["Observe without an Act"]),
    ("second Act without Observe", lambda c, s: (s.act(FRAME), s.act(FRAME)), C.FAILED_PRECONDITION,
     ["Act again before Observe"]),
    ("action space that does not match", lambda c, s: c.open_session(OBS, spaces.Discrete(4)),
     C.FAILED_PRECONDITION, ["action box low [-1.0, -1.0]", "action discrete n=4"]),
    ("bad spec", lambda c, s: c.open_session(spaces.Box(0, 255, (60, 60, 3), np.uint8), ACT),
     C.INVALID_ARGUMENT, ["multiples of 16", "60x60"]),
]


@pytest.fixture(scope="module")
def shared_server():
    from reswm_client.server import LocalServer

    with LocalServer(preset="tiny", args=("--set", "train.prefill_steps=1000000")) as server:
        yield server


@pytest.mark.parametrize("name,bad,code,words", CASES, ids=[c[0] for c in CASES])
def test_bad_request_gets_its_code_and_a_good_client_is_unaffected(shared_server, name, bad, code, words):
    with AgentClient(shared_server.address, timeout=30) as good_c, AgentClient(shared_server.address, timeout=30) as c:
        good = good_c.open_session(OBS, ACT)
        good.act(FRAME)
        before = good_c.status()
        s = c.open_session(OBS, ACT)
        with pytest.raises(grpc.RpcError) as err:
            bad(c, s)
        assert err.value.code() == code, err.value.details()
        for w in words:
            assert w in err.value.details(), (w, err.value.details())
        # The good client goes on mid-episode: its step and the episode's end are kept.
        good.observe(FRAME, 1.0, False, False)
        good.act(FRAME)
        good.observe(FRAME, 1.0, False, True)
        after = good_c.status()
        assert after.steps_ingested - before.steps_ingested >= 2
        assert after.episodes_stored == before.episodes_stored + 1
        assert after.replay_steps >= before.replay_steps + 2
        good.close()


def test_non_finite_vector_observations_are_refused(client):
    space = spaces.Box(-np.inf, np.inf, (3,), np.float32)
    agent = client.open_session(space, ACT)
    for bad in (np.nan, np.inf):
        with pytest.raises(grpc.RpcError) as err:
            agent.act(np.array([0.0, bad, 1.0], np.float32))
        assert err.value.code() == C.INVALID_ARGUMENT
        assert "finite" in err.value.details() and "index 1" in err.value.details()
    # Finite but beyond act.max_abs_value: values that overflow the model's activations.
    for bad, shown in ((1e20, "1e20"), (-3e38, "-3e38")):
        with pytest.raises(grpc.RpcError) as err:
            agent.act(np.array([0.0, bad, 1.0], np.float32))
        assert err.value.code() == C.INVALID_ARGUMENT
        assert "within ±1e6 (act.max_abs_value)" in err.value.details() and shown in err.value.details()
    agent.act(np.array([1e5, -1e5, 0.0], np.float32))  # the session is fine, and large values pass
    assert np.isfinite(agent.last.action).all()


def test_an_unknown_method_is_told_what_the_server_serves(client):
    for path in ("/reswm.v1.Agent/NoSuchMethod", "/no.such.Service/Call"):
        call = client._channel.unary_unary(path, request_serializer=None, response_deserializer=None)
        with pytest.raises(grpc.RpcError) as err:
            call(b"", timeout=10)
        assert err.value.code() == C.UNIMPLEMENTED, path
        assert "this server serves reswm.v1.Agent" in err.value.details(), (path, err.value.details())
    client.status()  # and it goes on serving
