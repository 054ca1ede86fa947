"""``ModuleMap[M]``: a ``torch.nn.ModuleDict`` whose values are all of one module type, for type checkers."""

from __future__ import annotations

from collections.abc import ItemsView, ValuesView
from typing import TYPE_CHECKING, Generic, TypeVar

import torch

M = TypeVar("M", bound=torch.nn.Module)


class ModuleMap(torch.nn.ModuleDict, Generic[M]):
    """A :class:`torch.nn.ModuleDict` (same behaviour, same state-dict keys) whose values are ``M``: item
    access, ``values()`` and ``items()`` are typed ``M`` instead of ``Module``."""

    if TYPE_CHECKING:  # pragma: no cover - the narrowed signatures, for type checkers only

        def __getitem__(self, key: str) -> M: ...

        def values(self) -> ValuesView[M]: ...

        def items(self) -> ItemsView[str, M]: ...
