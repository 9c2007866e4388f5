"""Environments and runnable studies; importing this package registers the environments with gymnasium."""

from experiments.envs import register_envs

register_envs()
