"""The borrow-pit task: a vectorized numpy core and a PettingZoo wrapper."""

from trainer.env.pettingzoo_env import BorrowPitParallelEnv, parallel_env
from trainer.env.task import TaskConfig
from trainer.env.vector import EnvState, VectorEnv

__all__ = ["BorrowPitParallelEnv", "EnvState", "TaskConfig", "VectorEnv", "parallel_env"]
