"""Suite variants as data: one :class:`VariantSpec` per ID->OOD variant, read from YAML, validated against its family.

A variant names a *family* (a ManiSkill task with this project's ID distribution: ``stack_cube``, ``pick_cube``,
``stack_pyramid``) and says what its OOD condition changes. ID is always the family's default distribution, so
every variant of a family shares its ID demos and base policy. Two kinds of change:

* *static* (set at reset): per object, the OOD spawn ``region`` (xy box), ``yaw_deg`` range, ``half_size`` range
  (the picked cube of ``stack_cube``) or ``height`` range (the goal of ``pick_cube``);
* *stage-triggered* (``trigger``): in the OOD condition an object moves by an ``offset`` drawn per episode (uniform
  per axis) ``delay`` steps (drawn per episode) after a family stage first begins.

Every range is ``[low, high]`` (a single number means exactly that value) and is drawn uniformly per episode with
the episode's seed. A variant file is a YAML list of variants, or a mapping with a ``variants:`` list::

    - name: StackCube-Green-Far
      family: stack_cube
      change: green cube anywhere 20-35 cm out
      affected_phases: [transport, lower, release]
      horizon: 100
      ood:
        cubeB: {region: [[-0.10, 0.20], [0.10, 0.35]], yaw_deg: [-45, 45]}
      milestone: {stage: placed, by_step: 60}

This module only validates; :func:`tdagger_dist.sim.registry.register_variants` makes the envs.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tdagger_dist.core.yaml_file import load_yaml

Range = tuple[float, float]
Box = tuple[tuple[float, float], tuple[float, float]]  # ((x_lo, y_lo), (x_hi, y_hi)) in metres, world frame


@dataclass(frozen=True)
class ObjectDefaults:
    """An object's ID distribution in its family: xy box (metres), yaw range (degrees), size and height."""

    region: Box
    yaw_deg: Range | None = (-15.0, 15.0)  # None: the object has no yaw (the goal marker)
    half_size: Range | None = None  # None: the size cannot change
    height: Range | None = None  # None: placed on the table (z = half size)


@dataclass(frozen=True)
class Family:
    """A suite family: its objects' ID distribution, stage names (triggers, milestones), oracle phases."""

    name: str
    instruction: str
    objects: Mapping[str, ObjectDefaults]
    stages: tuple[str, ...]  # latched predicates the env evaluates every step (``TaskEnv.progress``)
    phases: tuple[str, ...]  # the oracle's phases (TASR target intervals)


FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family(
            "stack_cube",
            "pick up the red cube and stack it on the green cube",
            {
                "cubeA": ObjectDefaults(((-0.05, -0.15), (0.05, -0.05)), half_size=(0.02, 0.02)),
                "cubeB": ObjectDefaults(((-0.05, 0.05), (0.05, 0.15))),
            },
            ("grasp", "placed"),
            ("reach", "descend", "grasp", "lift", "transport", "lower", "release", "retreat"),
        ),
        Family(
            "pick_cube",
            "pick up the red cube and move it to the green goal",
            {
                "cube": ObjectDefaults(((-0.05, -0.10), (0.05, 0.0))),
                "goal_site": ObjectDefaults(((-0.05, 0.0), (0.05, 0.10)), yaw_deg=None, height=(0.08, 0.20)),
            },
            ("grasp", "lifted", "at_goal"),
            ("reach", "descend", "grasp", "lift", "transport"),
        ),
        Family(
            "stack_pyramid",
            "put the red cube next to the green cube and stack the blue cube on top of both",
            {
                "cubeA": ObjectDefaults(((-0.04, -0.25), (0.04, -0.17))),
                "cubeB": ObjectDefaults(((-0.04, -0.07), (0.04, 0.01))),
                "cubeC": ObjectDefaults(((-0.04, 0.17), (0.04, 0.25))),
            },
            ("grasp_a", "pair", "grasp_c"),
            ("reach_a", "grasp_a", "place_a", "reach_c", "grasp_c", "place_c", "retreat"),
        ),
    )
}

#: Where the robot can work: xy of any spawn region (metres, world frame; the robot base is at x = -0.615).
WORKSPACE: Box = ((-0.25, -0.35), (0.20, 0.40))


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


def _as_range(name: str, value: Any) -> Any:
    """A number means the degenerate range [v, v]; a pair must be ordered."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        return (float(value), float(value))
    if isinstance(value, list | tuple) and len(value) == 2 and value[0] > value[1]:
        raise ValueError(f"{name}={list(value)} must be [low, high] with low <= high")
    return value


class ObjectChange(_Frozen):
    """What the OOD condition changes about one object at reset (unset: the family's ID distribution)."""

    region: Box | None = None
    yaw_deg: Range | None = None
    half_size: Range | None = None
    height: Range | None = None

    @field_validator("yaw_deg", "half_size", "height", mode="before")
    @classmethod
    def _ranges(cls, v: Any, info: Any) -> Any:
        return None if v is None else _as_range(info.field_name, v)

    @field_validator("region")
    @classmethod
    def _box(cls, v: Box | None) -> Box | None:
        if v is None:
            return v
        (x0, y0), (x1, y1) = v
        (wx0, wy0), (wx1, wy1) = WORKSPACE
        if x0 > x1 or y0 > y1:
            raise ValueError(f"region={[list(v[0]), list(v[1])]} must be [[x_lo, y_lo], [x_hi, y_hi]] with lo <= hi")
        if x0 < wx0 or x1 > wx1 or y0 < wy0 or y1 > wy1:
            raise ValueError(f"region={[list(v[0]), list(v[1])]} leaves the workspace {WORKSPACE}")
        return v

    @field_validator("half_size")
    @classmethod
    def _size(cls, v: Range | None) -> Range | None:
        if v is not None and not (v[0] >= 0.008 and v[1] <= 0.03):
            raise ValueError(f"half_size={list(v)} must lie in [0.008, 0.03] m (the gripper opens to 8 cm)")
        return v


class Trigger(_Frozen):
    """A stage-triggered change: ``object`` moves by ``offset`` (metres) ``delay`` steps after ``stage`` begins."""

    object: str
    stage: str
    offset: dict[Literal["x", "y", "z"], Range]
    delay: tuple[int, int] = (0, 0)

    @field_validator("offset", mode="before")
    @classmethod
    def _offsets(cls, v: Any) -> Any:
        return {k: _as_range(f"offset.{k}", r) for k, r in v.items()} if isinstance(v, dict) else v

    @field_validator("delay", mode="before")
    @classmethod
    def _delay(cls, v: Any) -> Any:
        v = (v, v) if isinstance(v, int) and not isinstance(v, bool) else v
        if isinstance(v, list | tuple) and len(v) == 2 and (v[0] < 0 or v[0] > v[1]):
            raise ValueError(f"delay={list(v)} must be [low, high] steps with 0 <= low <= high")
        return v


class Milestone(_Frozen):
    """The HG-DAgger-style rule's milestone: ``stage`` should be reached by env step ``by_step``."""

    stage: str
    by_step: int = Field(ge=1)


class VariantSpec(_Frozen):
    """One ID->OOD variant of a family (see the module docstring for the file format).

    ``affected_phases`` are the oracle phases whose steps form the TASR target interval; ``horizon`` is the episode
    limit in env steps (leave the oracle room to finish after a late takeover).
    """

    name: str = Field(pattern=r"^[A-Za-z][A-Za-z0-9_-]*$")
    family: str
    change: str
    affected_phases: tuple[str, ...]
    horizon: int = Field(ge=10, le=1000)
    instruction: str = ""  # empty: the family's instruction (filled in when the spec is read)
    ood: dict[str, ObjectChange] = Field(default_factory=dict)
    trigger: Trigger | None = None
    milestone: Milestone | None = None

    @model_validator(mode="before")
    @classmethod
    def _family_instruction(cls, data: Any) -> Any:
        if isinstance(data, dict) and not data.get("instruction") and data.get("family") in FAMILIES:
            data = {**data, "instruction": FAMILIES[data["family"]].instruction}
        return data

    @model_validator(mode="after")
    def _check(self) -> VariantSpec:
        if self.family not in FAMILIES:
            raise ValueError(f"family={self.family!r} is not a suite family; choose one of {sorted(FAMILIES)}")
        fam = FAMILIES[self.family]
        for obj, change in self.ood.items():
            if obj not in fam.objects:
                raise ValueError(f"ood.{obj}: {self.family} has objects {sorted(fam.objects)}")
            d = fam.objects[obj]
            for attr, supported in (("yaw_deg", d.yaw_deg), ("half_size", d.half_size), ("height", d.height)):
                if getattr(change, attr) is not None and supported is None:
                    raise ValueError(f"ood.{obj}.{attr}: {self.family}'s {obj} has no changeable {attr}")
        bad = [p for p in self.affected_phases if p not in fam.phases]
        if bad or not self.affected_phases:
            raise ValueError(f"affected_phases={list(self.affected_phases)} must be oracle phases of {fam.phases}")
        if self.trigger is not None:
            if self.trigger.object not in fam.objects:
                raise ValueError(f"trigger.object={self.trigger.object!r}: {self.family} has {sorted(fam.objects)}")
            if self.trigger.stage not in fam.stages:
                raise ValueError(f"trigger.stage={self.trigger.stage!r} must be one of {fam.stages}")
        if self.milestone is not None and self.milestone.stage not in fam.stages:
            raise ValueError(f"milestone.stage={self.milestone.stage!r} must be one of {fam.stages}")
        if self.milestone is not None and self.milestone.by_step >= self.horizon:
            raise ValueError(f"milestone.by_step={self.milestone.by_step} must be < horizon={self.horizon}")
        if not self.ood and self.trigger is None:
            raise ValueError(f"variant {self.name!r} changes nothing: give ood: and/or trigger:")
        return self

    # -- derived -------------------------------------------------------------------------------------------
    @property
    def env_id(self) -> str:
        """The ManiSkill env id this variant is registered under."""
        return f"TD-{self.name}-v1"

    @property
    def kind(self) -> Literal["static", "stage_triggered"]:
        """``stage_triggered`` when the OOD change happens mid-episode, else ``static``."""
        return "stage_triggered" if self.trigger is not None else "static"

    @property
    def max_episode_steps(self) -> int:
        """Alias of ``horizon`` (ManiSkill's name)."""
        return self.horizon

    @property
    def rebuild_each_reset(self) -> bool:
        """Whether an OOD episode must rebuild the scene at reset (an object's size is drawn per episode)."""
        return any(c.half_size is not None and c.half_size[0] != c.half_size[1] for c in self.ood.values())

    def distribution(self, condition: str, obj: str) -> ObjectDefaults:
        """Object ``obj``'s initial distribution under ``condition`` (OOD overrides on top of the family's ID)."""
        d = FAMILIES[self.family].objects[obj]
        change = self.ood.get(obj) if condition == "ood" else None
        if change is None:
            return d
        return ObjectDefaults(
            region=change.region or d.region,
            yaw_deg=change.yaw_deg or d.yaw_deg,
            half_size=change.half_size or d.half_size,
            height=change.height or d.height,
        )


def parse_variants(data: Any, *, source: str = "<data>") -> list[VariantSpec]:
    """Validate a YAML-loaded variant list (or ``{"variants": [...]}``); errors name the variant and the field."""
    items = data.get("variants") if isinstance(data, dict) else data
    if not isinstance(items, list) or not items:
        raise ValueError(f"{source}: expected a non-empty list of variants (or a mapping with 'variants:')")
    out, seen = [], set()
    for i, item in enumerate(items):
        label = item.get("name", f"#{i}") if isinstance(item, dict) else f"#{i}"
        try:
            spec = VariantSpec.model_validate(item)
        except ValidationError as err:
            raise ValueError(f"{source}: variant {label!r}: {_first_error(err)}") from None
        if spec.name in seen:
            raise ValueError(f"{source}: variant {spec.name!r} is defined twice")
        seen.add(spec.name)
        out.append(spec)
    return out


def load_variants(paths: str | Path | Iterable[str | Path]) -> list[VariantSpec]:
    """Read and validate variant files (YAML)."""
    paths = [paths] if isinstance(paths, str | Path) else list(paths)
    out: list[VariantSpec] = []
    for p in paths:
        path = Path(p)
        if not path.is_file():
            raise ValueError(f"variant file {str(path)!r} does not exist")
        out.extend(parse_variants(load_yaml(path, what="variants file"), source=str(path)))
    return out


def _first_error(err: ValidationError) -> str:
    e = err.errors()[0]
    where = ".".join(str(x) for x in e["loc"])
    msg = re.sub(r"^Value error, ", "", e["msg"])
    return f"{where}: {msg}" if where else msg
