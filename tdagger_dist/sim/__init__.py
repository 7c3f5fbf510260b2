"""ManiSkill3 ID->OOD task suite, scripted oracle experts and the env factory. No ray."""

from tdagger_dist.sim.registry import CONDITIONS, TASKS, TaskSpec, get_task, task_names

__all__ = ["CONDITIONS", "TASKS", "TaskSpec", "get_task", "task_names"]
