"""A faster constructor for the frozen dataclasses built on every control tick (states, outputs, torques).

A ``@dataclass(frozen=True)`` stores each field with its own ``object.__setattr__`` call (its
``__setattr__`` raises): a 31-field :class:`onboard.core.ftppc.ControlOutput` took more than twice as
long to build as with :func:`fast_frozen` (``timeit`` on the development machine), and the simulator builds
several such objects per robot and tick. :func:`fast_frozen` gives the class a constructor with the same
signature (names, order, defaults) that builds the instance as a plain twin class (same layout, no
``__setattr__`` of its own), stores the fields with plain attribute assignments, the fastest store CPython
has, and then makes it an instance of the class (``__class__`` assignment): 10 fields took 0.43 µs against
0.77 µs when filling the instance's ``__dict__`` in one update, 31 fields 1.07 against 2.3 µs (``timeit`` on
thread time, the development machine). The constructor is a ``__new__`` (``__init__`` is ``object``'s), and
``__reduce__`` rebuilds an instance from its fields (pickle, ``copy``). Everything else is the dataclass's
own: the fields, ``__eq__``, ``__hash__``, ``__repr__``, ``dataclasses.replace`` / ``asdict`` / ``fields``,
and immutability (assigning an attribute still raises ``dataclasses.FrozenInstanceError``).

Only for plain frozen dataclasses: no ``__post_init__``, no ``default_factory``, no ``InitVar``, no
``__slots__`` (``TypeError`` at class creation otherwise).
"""

from __future__ import annotations

import dataclasses
import types
from typing import Any, TypeVar

__all__ = ["fast_frozen"]

T = TypeVar("T")


def fast_frozen(cls: type[T]) -> type[T]:
    """Give the frozen dataclass ``cls`` the faster constructor of the module docstring; returns ``cls``.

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
    # the twin: a class with the bases of cls, hence its instance layout, without its __setattr__
    bases = getattr(cls, "__orig_bases__", cls.__bases__)  # Generic[M] stays Generic[M]
    twin: type[Any] = types.new_class(
        f"_{cls.__name__}Twin", bases, exec_body=lambda ns: ns.update(__module__=cls.__module__)
    )
    try:
        probe: Any = object.__new__(twin)
        probe.__class__ = cls
    except TypeError as exc:
        raise TypeError(f"fast_frozen: {cls.__name__} cannot be built as a twin: {exc}") from None
    setattr_of_twin: Any = twin.__setattr__
    if setattr_of_twin is not object.__setattr__:  # e.g. a frozen dataclass as a base
        raise TypeError(f"fast_frozen: a base class of {cls.__name__} has its own __setattr__")
    ns: dict[str, Any] = {"_new": object.__new__, "_twin": twin}
    args: list[str] = []
    for f in fields:
        if f.default is dataclasses.MISSING:
            args.append(f.name)
        else:
            ns[f"_default_{f.name}"] = f.default
            args.append(f"{f.name}=_default_{f.name}")
    stores = "".join(f"    self.{f.name} = {f.name}\n" for f in fields)
    names = ", ".join(f"self.{f.name}" for f in fields)
    src = (
        f"def __new__(cls, {', '.join(args)}):\n    self = _new(_twin)\n{stores}    self.__class__ = cls\n"
        f"    return self\n"
        f"def __reduce__(self):\n    return (self.__class__, ({names}{',' if len(fields) == 1 else ''}))\n"
    )
    exec(src, ns)  # the way dataclasses builds its own __init__
    new, reduce = ns["__new__"], ns["__reduce__"]
    new.__qualname__ = f"{cls.__qualname__}.__new__"
    new.__doc__ = cls.__init__.__doc__
    reduce.__qualname__ = f"{cls.__qualname__}.__reduce__"
    cls.__new__ = staticmethod(new)  # type: ignore[method-assign,assignment]
    cls.__init__ = object.__init__  # type: ignore[method-assign,assignment]
    cls.__reduce__ = reduce  # type: ignore[method-assign,assignment]
    return cls
