"""DeepMind Control and Atari as ``gymnasium.Env``, named by one entry point.

>>> import reswm_envs
>>> env = reswm_envs.make("dmc/cartpole-swingup")   # 64x64x3 uint8 pixels
>>> env = reswm_envs.make("atari/pong")             # 64x64x1 uint8 grayscale, frame skip 4
"""
from reswm_envs.registry import make, make_env

__all__ = ["make", "make_env"]
