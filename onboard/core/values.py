"""A faster constructor for the frozen dataclasses built on every control tick (states, outputs, torques).

A ``@dataclass(frozen=True)`` stores each field with its own ``object.__setattr__`` call (its
``__setattr__`` raises): a 31-field :class:`onboard.core.ftppc.ControlOutput` took more than twice as
long to build as with :func:`fast_frozen` (``timeit`` on the development machine), and the simulator builds
several such objects per robot and tick. :func:`fast_frozen` replaces only the class's
``__init__`` by one with the same signature (names, order, defaults) that fills the instance's ``__dict__``
in one update. Everything else is the dataclass's own: the fields, ``__eq__``, ``__hash__``, ``__repr__``,
``dataclasses.replace`` / ``asdict`` / ``fields``, and immutability (assigning an attribute still raises
``dataclasses.FrozenInstanceError``).

Only for plain frozen dataclasses: no ``__post_init__``, no ``default_factory``, no ``InitVar``, no
``__slots__`` (``TypeError`` at class creation otherwise).
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

__all__ = ["fast_frozen"]

T = TypeVar("T")


def fast_frozen(cls: type[T]) -> type[T]:
    """Give the frozen dataclass ``cls`` the faster ``__init__`` of the module docstring; returns ``cls``.

    Apply it above ``@dataclass(frozen=True)``."""
    params = getattr(cls, "__dataclass_params__", None)
    if params is None or not params.frozen:
        raise TypeError(f"fast_frozen: {cls.__name__} is not a frozen dataclass")
    if hasattr(cls, "__post_init__") or "__slots__" in cls.__dict__:
        raise TypeError(f"fast_frozen: {cls.__name__} has __post_init__ or __slots__")
    fields = [f for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    if any(not f.init or f.default_factory is not dataclasses.MISSING for f in fields):
        raise TypeError(f"fast_frozen: {cls.__name__} has a field without init or with a default_factory")
    if len(getattr(cls, "__dataclass_fields__", {})) != len(fields):  # InitVar or ClassVar pseudo-fields
        raise TypeError(f"fast_frozen: {cls.__name__} has InitVar or ClassVar fields")
    ns: dict[str, Any] = {}
    args: list[str] = []
    for f in fields:
        if f.default is dataclasses.MISSING:
            args.append(f.name)
        else:
            ns[f"_default_{f.name}"] = f.default
            args.append(f"{f.name}=_default_{f.name}")
    store = ", ".join(f"{f.name!r}: {f.name}" for f in fields)
    src = f"def __init__(self, {', '.join(args)}):\n    self.__dict__.update({{{store}}})\n"
    exec(src, ns)  # the way dataclasses builds its own __init__
    init = ns["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__doc__ = cls.__init__.__doc__
    cls.__init__ = init  # type: ignore[method-assign]
    return cls
