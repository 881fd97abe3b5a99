"""Frozen records that are cheap to build: ``@quick_init`` over ``@dataclass(frozen=True)``.

A frozen dataclass's generated ``__init__`` sets each field with ``object.__setattr__(self, name, value)``, looking
the method up again for every field, and a control tick builds about 40 records. ``quick_init`` gives the class an
``__init__`` that makes the same calls with that method bound once to the instance (as attrs does): the same
parameters, defaults and keyword-only fields, the same instance afterwards (fields, equality, hash, repr, pickling
untouched), a quarter faster (a record of 8 floats: 1.28 → 0.95 µs, best of 7 × 50,000, on the host of
docs/benchmarks.md, 2026-12-22). A class with ``__post_init__``, fields outside ``__init__``, default
factories or ``InitVar``s is refused with a TypeError at import: those keep the dataclass's own ``__init__``.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import TypeVar

_T = TypeVar("_T")


def quick_init(cls: type[_T]) -> type[_T]:
    """Replace a frozen dataclass's ``__init__`` by one that binds ``object.__setattr__`` once (see the module)."""
    params = getattr(cls, "__dataclass_params__", None)
    if params is None or not params.frozen:
        raise TypeError(f"{cls.__qualname__}: quick_init is for frozen dataclasses")
    if hasattr(cls, "__post_init__"):
        raise TypeError(f"{cls.__qualname__}: has __post_init__; keep the dataclass's __init__")
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    # the dataclass's own __init__ takes exactly these (no InitVar, no field outside it)
    taken = list(inspect.signature(cls.__init__).parameters)[1:]
    if taken != [f.name for f in fields] or not all(f.init for f in fields):
        raise TypeError(f"{cls.__qualname__}: an InitVar or a field outside __init__; keep the dataclass's __init__")
    positional: list[str] = []
    keyword: list[str] = []
    names: dict[str, object] = {"__bind": object.__setattr__.__get__}
    body: list[str] = []
    for f in fields:
        if f.default_factory is not dataclasses.MISSING:
            raise TypeError(f"{cls.__qualname__}.{f.name}: a default factory; keep the dataclass's __init__")
        if f.name.startswith("__"):
            raise TypeError(f"{cls.__qualname__}.{f.name}: quick_init's own names start with two underscores")
        param = f.name
        if f.default is not dataclasses.MISSING:
            names[f"__default_{f.name}"] = f.default
            param = f"{f.name}=__default_{f.name}"
        (keyword if f.kw_only else positional).append(param)
        body.append(f"    __set({f.name!r}, {f.name})")
    args = ", ".join(["__self", *positional, *(["*", *keyword] if keyword else [])])
    source = f"def __init__({args}):\n    __set = __bind(__self)\n" + ("\n".join(body) or "    pass") + "\n"
    namespace: dict[str, object] = {}
    exec(source, names, namespace)  # the class's own field names, as dataclasses does
    init = namespace["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"  # type: ignore[attr-defined]
    init.__annotations__ = dict(cls.__init__.__annotations__)
    cls.__init__ = init  # type: ignore[assignment]
    return cls
