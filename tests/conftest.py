"""End-to-end fixtures: the real agent-server binary on a free loopback port."""
import pytest

from reswm_client import AgentClient, LocalServer


@pytest.fixture
def server_factory(tmp_path):
    """Starts servers (preset ``tiny`` unless told otherwise) and stops them after the test."""
    started = []

    def start(preset="tiny", args=(), launcher=()):
        server = LocalServer(preset=preset, args=tuple(args), log_path=tmp_path / f"server{len(started)}.log",
                             launcher=tuple(launcher))
        started.append(server.start())
        return server

    yield start
    for server in started:
        server.stop()


@pytest.fixture
def server(server_factory):
    return server_factory()


@pytest.fixture
def client(server):
    with AgentClient(server.address, timeout=30) as c:
        yield c
