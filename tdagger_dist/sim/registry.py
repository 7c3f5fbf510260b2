"""The ID->OOD task suite registry: one :class:`TaskSpec` per variant, registered by decorator."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, TypeVar

ShiftKind = Literal["static", "stage_triggered"]
CONDITIONS = ("id", "ood")


@dataclass(frozen=True)
class TaskSpec:
    """A suite variant: its ManiSkill env id, what the OOD condition changes, and which oracle phases it affects.

    ``affected_phases`` are the oracle phase names whose steps form the TASR target interval; ``max_episode_steps``
    leaves the oracle room to finish after a late takeover.
    """

    name: str
    family: str
    env_id: str
    instruction: str
    kind: ShiftKind
    change: str
    affected_phases: tuple[str, ...]
    max_episode_steps: int


TASKS: dict[str, TaskSpec] = {}
_T = TypeVar("_T", bound=type)


def register_task(spec: TaskSpec) -> Callable[[_T], _T]:
    """Class decorator: record ``spec`` in :data:`TASKS` (the class itself is registered with ManiSkill apart)."""

    def wrap(cls: _T) -> _T:
        if spec.name in TASKS:
            raise ValueError(f"task {spec.name!r} is already registered")
        TASKS[spec.name] = spec
        cls.task_spec = spec  # type: ignore[attr-defined]
        return cls

    return wrap


def get_task(name: str) -> TaskSpec:
    """Look up a registered task; unknown names raise with the list of choices."""
    _ensure_loaded()
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; choose one of {sorted(TASKS)}") from None


def task_names() -> list[str]:
    """All registered task names, in registration order."""
    _ensure_loaded()
    return list(TASKS)


def check_condition(condition: str) -> str:
    """Validate a condition name (``id`` or ``ood``)."""
    if condition not in CONDITIONS:
        raise ValueError(f"condition={condition!r} must be one of {CONDITIONS}")
    return condition


def _ensure_loaded() -> None:
    # Importing the env module registers every variant (it imports mani_skill, so it is deferred to first use).
    from tdagger_dist.sim import envs  # noqa: F401
