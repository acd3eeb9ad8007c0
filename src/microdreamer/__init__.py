"""microdreamer: model-based RL for ultrasound-driven microrobot swarms."""

from .registration import register_envs

__version__ = "0.1.0"

register_envs()
