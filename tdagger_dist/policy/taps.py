"""Bridge-feature taps: expose the bridge feature z (B, d) of any torch policy without changing its code.

:class:`BridgeTap` registers a forward hook on a submodule (``"bridge"``, ``"model.encoder"``) and keeps its latest
output; :class:`MethodTap` wraps a method whose return value is the feature but is not a module output (lerobot's
Diffusion Policy builds its global conditioning in ``_prepare_global_conditioning``). Both are context managers,
keep the latest capture in ``.last`` (detached, shared storage with the module's output) and count captures in
``.calls``; ``remove()`` undoes the hook or the wrapper.

A tap sees only forward passes that actually run: a policy that serves actions from a queued chunk (lerobot's
``select_action`` between chunk queries) leaves ``.last`` at the feature of the query that produced the chunk.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor, nn

Reduce = str | Callable[[Tensor], Tensor] | None

#: Named reductions of a captured (token) tensor to (B, d).
REDUCTIONS: dict[str, Callable[[Tensor], Tensor]] = {
    "mean_tokens": lambda x: x.mean(dim=1),  # batch-first tokens (B, S, d) -> (B, d)
    "mean_tokens_seq_first": lambda x: x.mean(dim=0),  # sequence-first tokens (S, B, d) -> (B, d), e.g. lerobot ACT
    "first_token": lambda x: x[:, 0],  # (B, S, d) -> (B, d), a CLS-style token
    "flatten": lambda x: x.flatten(start_dim=1),  # (B, ...) -> (B, prod(...))
}
_MAX_LISTED = 20


def _resolve_reduce(reduce: Reduce) -> Callable[[Tensor], Tensor] | None:
    if reduce is None or callable(reduce):
        return reduce
    try:
        return REDUCTIONS[reduce]
    except KeyError:
        raise ValueError(f"unknown reduce={reduce!r}; choose one of {sorted(REDUCTIONS)} or pass a callable") from None


def _first_tensor(output: Any, select: str | int | None, where: str) -> Tensor:
    """The feature tensor inside a module/method output: itself, ``output[select]``, or a sequence's first tensor."""
    if select is not None:
        try:
            output = output[select]
        except (KeyError, IndexError, TypeError) as err:
            keys = list(output.keys()) if isinstance(output, Mapping) else type(output).__name__
            raise ValueError(f"{where}: cannot select {select!r} from its output ({keys})") from err
    if isinstance(output, Tensor):
        return output
    if isinstance(output, tuple | list):
        for item in output:
            if isinstance(item, Tensor):
                return item
    raise TypeError(f"{where} produced {type(output).__name__}, not a tensor; pass select= to pick one")


class _Capture:
    """Shared capture logic: select, reduce, detach, count; context-manager protocol."""

    def __init__(self, where: str, reduce: Reduce, select: str | int | None) -> None:
        self.where = where
        self.select = select
        self._reduce = _resolve_reduce(reduce)
        self.last: Tensor | None = None
        self.calls = 0

    def _capture(self, output: Any) -> None:
        feature = _first_tensor(output, self.select, self.where)
        if self._reduce is not None:
            feature = self._reduce(feature)
        self.last = feature.detach()
        self.calls += 1

    def value(self) -> Tensor:
        """The latest capture; raises if no forward pass has gone through the tap yet."""
        if self.last is None:
            raise RuntimeError(f"nothing captured at {self.where!r} yet: run the policy first")
        return self.last

    def clear(self) -> None:
        """Forget the latest capture (e.g. at episode start), so stale features cannot be read."""
        self.last = None

    def remove(self) -> None:  # pragma: no cover - overridden
        """Detach the tap from the module."""
        raise NotImplementedError

    def __enter__(self) -> _Capture:
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()


class BridgeTap(_Capture):
    """Forward hook on the submodule at dotted ``path`` of ``module`` capturing its output as the bridge feature.

    ``select`` picks a dict key or tuple index of the output (default: the output itself if a tensor, else the
    first tensor of a tuple/list); ``reduce`` maps it to (B, d): a name from :data:`REDUCTIONS`
    (``"mean_tokens"`` = mean over dim 1) or a callable. ``path=""`` taps the root module. An unknown path
    raises ``ValueError`` listing the first 20 module names, shallowest first.
    """

    def __init__(self, module: nn.Module, path: str, *, reduce: Reduce = None, select: str | int | None = None) -> None:
        super().__init__(path, reduce, select)
        modules = dict(module.named_modules())
        if path not in modules:
            # Shallow names first: the top-level parts are the likely taps, not a transformer's 30 internals.
            names = sorted((n for n in modules if n), key=lambda n: n.count("."))[:_MAX_LISTED]
            more = f" (first {_MAX_LISTED} of {len(modules) - 1})" if len(modules) - 1 > _MAX_LISTED else ""
            raise ValueError(f"no submodule at path {path!r} in {type(module).__name__}; available{more}: {names}")
        self.module = modules[path]
        self._handle: torch.utils.hooks.RemovableHandle | None = self.module.register_forward_hook(self._hook)

    def _hook(self, _module: nn.Module, _inputs: Any, output: Any) -> None:
        self._capture(output)

    def remove(self) -> None:
        """Remove the forward hook (idempotent)."""
        if self._handle is not None:
            self._handle.remove()
            self._handle = None

    def __enter__(self) -> BridgeTap:
        return self


class MethodTap(_Capture):
    """Wrap the method at dotted ``path`` of ``obj`` (e.g. ``"diffusion._prepare_global_conditioning"``).

    The wrapper is set on the *instance* (the class is untouched) and calls the original, captures its return
    value (``select``/``reduce`` as in :class:`BridgeTap`) and returns it unchanged. ``remove()`` restores it.
    """

    def __init__(self, obj: Any, path: str, *, reduce: Reduce = None, select: str | int | None = None) -> None:
        super().__init__(path, reduce, select)
        *owner_path, name = path.split(".")
        owner = obj
        for i, part in enumerate(owner_path):
            if not hasattr(owner, part):
                raise ValueError(f"{type(obj).__name__} has no attribute {'.'.join(owner_path[: i + 1])!r}")
            owner = getattr(owner, part)
        original = getattr(owner, name, None)
        if not callable(original):
            raise ValueError(f"{path!r} of {type(obj).__name__} is not a method (got {type(original).__name__})")
        self._owner, self._name, self._original = owner, name, original
        self._had_instance_attr = name in getattr(owner, "__dict__", {})

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            result = original(*args, **kwargs)
            self._capture(result)
            return result

        object.__setattr__(owner, name, wrapper)
        self._installed = True

    def remove(self) -> None:
        """Restore the original method (idempotent)."""
        if not self._installed:
            return
        if self._had_instance_attr:
            object.__setattr__(self._owner, self._name, self._original)
        else:
            object.__delattr__(self._owner, self._name)
        self._installed = False

    def __enter__(self) -> MethodTap:
        return self
