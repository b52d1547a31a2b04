"""Python client of the ResWM agent server."""
from reswm_client.client import Action, AgentClient, Session, encode_obs, env_spec
from reswm_client.server import LocalServer

__all__ = ["Action", "AgentClient", "LocalServer", "Session", "encode_obs", "env_spec"]
