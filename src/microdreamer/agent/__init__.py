"""DreamerV3 agent in PyTorch (sees Gymnasium spaces only; never imports environments).

>>> cfg = AgentConfig.from_preset("tiny")
>>> agent = Agent(env.observation_space, env.action_space, cfg)          # doctest: +SKIP
>>> action, state = agent.policy(obs, agent.initial_state(n), is_first)  # doctest: +SKIP
>>> metrics = agent.train(batch)                                         # doctest: +SKIP
"""

from .agent import Agent
from .presets import PRESETS, AgentConfig

__all__ = ["Agent", "AgentConfig", "PRESETS"]
