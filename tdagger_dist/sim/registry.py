"""The ID->OOD task suite registry: one :class:`~tdagger_dist.sim.variants.VariantSpec` per variant, by name.

The built-in suite is the variant file ``sim/suite.yaml``, loaded on first use; :func:`register_variants` adds a
user's variants (from :func:`~tdagger_dist.sim.variants.load_variants`) the same way. Registering is idempotent for
an identical definition and refuses a different one under a taken name. No simulator is imported here: the env class
of a variant is made when an env is first built (``sim.envs.env_class``).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from tdagger_dist.sim.variants import VariantSpec, load_variants

#: A registered variant (the name the rest of the code uses).
TaskSpec = VariantSpec
CONDITIONS = ("id", "ood")
SUITE_FILE = Path(__file__).with_name("suite.yaml")
TASKS: dict[str, VariantSpec] = {}
_loaded = False


def register_variants(specs: Iterable[VariantSpec | dict[str, Any]]) -> list[str]:
    """Add variants (specs or their plain dicts) to the suite; returns their names."""
    _ensure_loaded()
    return [_register(VariantSpec.model_validate(s) if isinstance(s, dict) else s) for s in specs]


def _register(spec: VariantSpec) -> str:
    known = TASKS.get(spec.name)
    if known is not None and known != spec:
        raise ValueError(f"task {spec.name!r} is already registered with another definition")
    TASKS[spec.name] = spec
    return spec.name


def get_task(name: str) -> VariantSpec:
    """Look up a registered task; unknown names raise with the list of choices."""
    _ensure_loaded()
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; choose one of {sorted(TASKS)}") from None


def task_names() -> list[str]:
    """All registered task names, in registration order (the built-in suite first)."""
    _ensure_loaded()
    return list(TASKS)


def check_condition(condition: str) -> str:
    """Validate a condition name (``id`` or ``ood``)."""
    if condition not in CONDITIONS:
        raise ValueError(f"condition={condition!r} must be one of {CONDITIONS}")
    return condition


def _ensure_loaded() -> None:
    global _loaded
    if not _loaded:
        _loaded = True
        for spec in load_variants(SUITE_FILE):
            _register(spec)
