"""Schemas: round trips and rejections, property-based."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from factories import examples
from hypothesis import given, settings
from hypothesis import strategies as st

from esther_shared import schemas as s

EXAMPLES = {type(m).__name__: m for m in examples()}


def test_every_topic_model_has_an_example() -> None:
    assert set(EXAMPLES) == {m.__name__ for m in s.ALL_MESSAGES}


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_round_trip(name: str) -> None:
    m = EXAMPLES[name]
    assert s.decode(type(m), s.encode(m)) == m


def _leaves(obj: Any, path: tuple = ()) -> list[tuple]:
    if isinstance(obj, dict):
        return [p for k, v in obj.items() for p in _leaves(v, (*path, k))]
    if isinstance(obj, list):
        return [p for i, v in enumerate(obj) for p in _leaves(v, (*path, i))]
    return [path]


def _set(obj: Any, path: tuple, value: Any) -> None:
    for p in path[:-1]:
        obj = obj[p]
    obj[path[-1]] = value


def _is_cov(path: tuple) -> bool:
    return any(isinstance(p, str) and "covariance" in p for p in path)


finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)


@settings(max_examples=300, deadline=None)
@given(name=st.sampled_from(sorted(EXAMPLES)), data=st.data())
def test_round_trip_with_random_floats(name: str, data: st.DataObject) -> None:
    m = EXAMPLES[name]
    d = json.loads(s.encode(m))
    for path in _leaves(d):
        v = d
        for p in path:
            v = v[p]
        if isinstance(v, float) and not _is_cov(path) and path[0] not in ("t_cross_std", "racket_speed"):
            _set(d, path, data.draw(finite))
    payload = json.dumps(d).encode()
    try:
        out = s.decode(type(m), payload)
    except s.MessageError as e:  # only constraints like ge=0 or increasing times may refuse
        assert e.field
        return
    assert s.decode(type(m), s.encode(out)) == out


BAD_VALUES = [math.nan, math.inf, -math.inf, "x", None, [], {}, [1.0], [[1.0]], 1e400, True]


@settings(max_examples=1500, deadline=None)
@given(name=st.sampled_from(sorted(EXAMPLES)), data=st.data())
def test_malformed_is_rejected_with_its_field(name: str, data: st.DataObject) -> None:
    m = EXAMPLES[name]
    d = json.loads(s.encode(m))
    leaves = _leaves(d)
    path = data.draw(st.sampled_from(leaves))
    action = data.draw(st.sampled_from(["value", "drop", "extra", "version"]))
    if action == "value":
        _set(d, path, data.draw(st.sampled_from(BAD_VALUES)))
    elif action == "drop":
        if path[0] in type(m).model_fields and type(m).model_fields[path[0]].is_required():
            del d[path[0]]
        else:
            d["schema_version"] = 99
    elif action == "extra":
        d["unexpected_field"] = 1
    else:
        d["schema_version"] = data.draw(st.sampled_from([0, 2, "1", None]))
    payload = json.dumps(d, allow_nan=True).encode()
    try:
        out = s.decode(type(m), payload)
    except s.MessageError as e:
        assert e.field and e.model == type(m).__name__
        return
    # A few substitutions are still valid (None for an optional field, True for a bool, ...):
    # then the message must still be valid and round trip.
    assert s.decode(type(m), s.encode(out)) == out


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(max_size=300))
def test_random_bytes_are_rejected(payload: bytes) -> None:
    with pytest.raises(s.MessageError):
        s.decode(s.BallDetection, payload)


def test_rejections_name_the_field() -> None:
    d = json.loads(s.encode(EXAMPLES["BallDetection"]))
    d["position"] = [1.0, float("nan"), 2.0]
    with pytest.raises(s.MessageError) as e:
        s.decode(s.BallDetection, json.dumps(d, allow_nan=True))
    assert e.value.field == "position.1"
    d = json.loads(s.encode(EXAMPLES["BallDetection"]))
    d["covariance"] = [[1, 2, 0], [0, 1, 0], [0, 0, 1]]
    with pytest.raises(s.MessageError, match="symmetric") as e:
        s.decode(s.BallDetection, json.dumps(d))
    assert e.value.field == "covariance"
    d["covariance"] = [[1, 2, 0], [2, 1, 0], [0, 0, 1]]  # symmetric, eigenvalue -1
    with pytest.raises(s.MessageError, match="semi-definite"):
        s.decode(s.BallDetection, json.dumps(d))
    d["covariance"] = [[1, 0], [0, 1]]
    with pytest.raises(s.MessageError) as e:
        s.decode(s.BallDetection, json.dumps(d))
    assert e.value.field.startswith("covariance")


@settings(max_examples=200, deadline=None)
@given(st.lists(st.lists(finite, min_size=3, max_size=3), min_size=3, max_size=3))
def test_psd_covariances_accepted(a: list[list[float]]) -> None:
    import numpy as np

    A = np.asarray(a) * 1e-3
    cov = (A @ A.T).tolist()
    s.check_covariance(cov)


def test_arm_points_must_increase() -> None:
    m = EXAMPLES["ArmCommand"]
    d = json.loads(s.encode(m))
    d["points"][1]["t"] = 0.0
    with pytest.raises(s.MessageError, match="increase"):
        s.decode(s.ArmCommand, json.dumps(d))
