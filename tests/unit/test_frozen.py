"""``quick_init``: the same records as the frozen dataclass's own ``__init__`` makes, or a refusal at decoration."""

from __future__ import annotations

import dataclasses
import inspect
import pickle
from dataclasses import InitVar, dataclass, field

import pytest

from tvc.control.status import TickStatus
from tvc.control.supervisor import LegFeedback
from tvc.frozen import quick_init
from tvc.io.counts import ServiceStatus

pytestmark = pytest.mark.parallel


@dataclass(frozen=True, slots=True)
class _Plain:
    a: float
    b: tuple[int, ...] = (1, 2)


@dataclass(frozen=True, kw_only=True)
class _Keywords(_Plain):
    c: str
    d: int = 4


def test_the_records_are_those_of_the_dataclass_init_with_its_signature_defaults_and_keywords():
    @quick_init
    @dataclass(frozen=True, kw_only=True)
    class QuickKeywords(_Plain):
        c: str
        d: int = 4

    assert inspect.signature(QuickKeywords) == inspect.signature(_Keywords)
    for args, kwargs in (((1.0,), {"c": "x"}), ((1.0, (3,)), {"c": "y", "d": 5}), ((), {"a": 2.0, "c": "z", "b": ()})):
        quick, own = QuickKeywords(*args, **kwargs), _Keywords(*args, **kwargs)
        assert dataclasses.astuple(quick) == dataclasses.astuple(own)
        assert repr(quick).rpartition("QuickKeywords")[2] == repr(own).rpartition("_Keywords")[2]
        assert quick == QuickKeywords(*args, **kwargs) and hash(quick) == hash(QuickKeywords(*args, **kwargs))
    with pytest.raises(TypeError):
        QuickKeywords(1.0, (1,), "c")  # type: ignore[misc]  # c is keyword-only, as in _Keywords
    with pytest.raises(TypeError):
        QuickKeywords(c="x")  # type: ignore[call-arg]  # a is required
    with pytest.raises(dataclasses.FrozenInstanceError):
        QuickKeywords(1.0, c="x").a = 2.0  # type: ignore[misc]


def test_the_services_records_keep_their_fields_pickle_and_replace():
    fb = LegFeedback(1, 200.0, 0.0, 3.0, 2, 0, 7, stamp_ns=5, frame_ns=6)  # type: ignore[arg-type]
    assert pickle.loads(pickle.dumps(fb)) == fb
    assert dataclasses.replace(fb, length_mm=201.0).length_mm == 201.0 and fb.length_mm == 200.0
    names = [f.name for f in dataclasses.fields(ServiceStatus)]
    assert list(inspect.signature(ServiceStatus).parameters) == names
    assert names[: len(dataclasses.fields(TickStatus))] == [f.name for f in dataclasses.fields(TickStatus)]


def test_what_it_cannot_copy_is_refused_at_decoration():
    with pytest.raises(TypeError, match="frozen"):
        quick_init(dataclass(type("Open", (), {"__annotations__": {"a": "int"}})))
    with pytest.raises(TypeError, match="__post_init__"):

        @quick_init
        @dataclass(frozen=True)
        class Post:
            a: int

            def __post_init__(self) -> None:
                pass

    with pytest.raises(TypeError, match="default factory"):

        @quick_init
        @dataclass(frozen=True)
        class Factory:
            a: list[int] = field(default_factory=list)

    with pytest.raises(TypeError, match="InitVar"):

        @quick_init
        @dataclass(frozen=True)
        class Var:
            a: int
            b: InitVar[int]

    with pytest.raises(TypeError, match="InitVar"):

        @quick_init
        @dataclass(frozen=True)
        class Hidden:
            a: int
            b: int = field(default=0, init=False)
