"""ManiSkill3 ID->OOD task suite, scripted oracle experts and the env factory. No ray."""

from tdagger_dist.sim.registry import CONDITIONS, TASKS, TaskSpec, get_task, register_variants, task_names
from tdagger_dist.sim.variants import VariantSpec, load_variants

__all__ = [
    "CONDITIONS",
    "TASKS",
    "TaskSpec",
    "VariantSpec",
    "get_task",
    "load_variants",
    "register_variants",
    "task_names",
]
