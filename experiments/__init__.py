"""Environments and runnable studies; importing this package registers the environments with gymnasium."""

from experiments.envs import register_envs
from experiments.hopper_env import register_hopper

register_envs()
register_hopper()
