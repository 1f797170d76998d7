"""Malformed inputs for the fuzz tests (tests/fuzz): a seeded mutation fuzzer and structure-aware cases.

The mutation fuzzer (numpy Generator, so a seed gives the same inputs on every machine) starts from
valid encodings and stacks 1-3 mutations: bit flips, byte overwrites, truncation, deleted or
repeated spans, inserted random bytes, splices of two encodings, JSON tokens that no schema allows
(NaN, Infinity, 1e999, huge integers) or that only physics refuses (1e308, negative and far-future
stamps), bytes that are not UTF-8, deep nesting, huge arrays, missing and extra fields, and pure
random bytes. The structure-aware cases (hypothesis) replace one field of a valid message with a
value of the wrong kind.

Whether a payload is malformed is the receiving bus's verdict (the schemas' ``decode``), read from
its counters: each payload must be rejected and counted, or (a mutant that is again a valid
message) delivered; never both dropped and uncounted.
"""

from __future__ import annotations

import functools
import json
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel

from esther_shared.schemas import MessageError, decode, encode

# Tokens that break a schema (non-finite, out of range for an int, wrong kind) or only physics.
TOKENS: tuple[bytes, ...] = (
    b"NaN", b"-NaN", b"Infinity", b"-Infinity", b"1e999", b"-1e999", b"1e308", b"-1e308", b"1e-320",
    b"99999999999999999999999999", b"-1", b"0", b"-0.0", b"null", b"true", b"false", b'""', b'"x"',
    b"[]", b"{}", b"[[]]", b'{"a":1}', b'"\\ud800"', b'"\\u0000"', b"-1e12", b"1e12", b"4294967296",
    b"18446744073709551616", b'"NaN"', b'"inf"',
)
NON_UTF8: tuple[bytes, ...] = (b"\xff", b"\xfe\xff", b"\xc3\x28", b"\xa0\xa1", b"\xe2\x28\xa1", b"\xf0\x28\x8c\x28",
                               b"\xed\xa0\x80", b"\xc0\xaf")
_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"')
N_OPS = 16


def is_valid(model: type[BaseModel], payload: bytes) -> bool:
    """The oracle: would the bus hand this payload to a subscriber of ``model``?"""
    try:
        decode(model, payload)
    except MessageError:
        return False
    return True


class Mutator:
    """Seeded mutations of valid encodings."""

    def __init__(self, rng: np.random.Generator, seeds: Sequence[bytes]) -> None:
        if not seeds:
            raise ValueError("the mutator needs at least one valid encoding")
        self.rng = rng
        self.seeds = [bytes(s) for s in seeds]
        self._dicts = [json.loads(s) for s in self.seeds]
        self._u: list[float] = []
        self._i = 0
        self._pool = rng.bytes(1 << 20)  # random bytes are cut from here (a generator call costs ~30 us)
        self._edits: list[bytes] = []  # field edits, re-encoded: drawn from a pool that grows to 1024

    def _int(self, hi: int, lo: int = 0) -> int:
        """Uniform in [lo, hi): from a block of the generator's doubles (a call per number costs ~5 us)."""
        if hi <= lo:
            return lo
        if self._i >= len(self._u):
            self._u = self.rng.random(1 << 16).tolist()
            self._i = 0
        u = self._u[self._i]
        self._i += 1
        return lo + int(u * (hi - lo))

    def _bytes(self, n: int) -> bytes:
        i = self._int(len(self._pool) - n)
        return self._pool[i:i + n]

    def _edit(self) -> bytes:
        if len(self._edits) < 1024 or self._int(8) == 0:
            e = (json.dumps(self._field_edit()) if self._int(2) else json.dumps(self._value_edit(), allow_nan=True))
            self._edits.append(e.encode())
            if len(self._edits) > 1024:
                self._edits[self._int(1024)] = self._edits.pop()
            return self._edits[-1]
        return self._edits[self._int(len(self._edits))]

    def _seed(self) -> bytes:
        return self.seeds[self._int(len(self.seeds))]

    def mutate(self, data: bytes) -> bytes:
        """One mutation of ``data`` (which may already be a mutant)."""
        n = len(data)
        op = self._int(N_OPS)
        if op == 0 and n:  # flip 1-8 bits
            b = bytearray(data)
            for _ in range(self._int(9, 1)):
                b[self._int(n)] ^= 1 << self._int(8)
            return bytes(b)
        if op == 1 and n:  # overwrite bytes with random ones
            b = bytearray(data)
            for _ in range(self._int(5, 1)):
                b[self._int(n)] = self._int(256)
            return bytes(b)
        if op == 2:  # truncate
            return data[: self._int(n + 1)]
        if op == 3 and n:  # delete a span
            i = self._int(n)
            return data[:i] + data[i + self._int(min(64, n - i) + 1, 1):]
        if op == 4:  # insert random bytes
            i = self._int(n + 1)
            return data[:i] + self._bytes(self._int(17, 1)) + data[i:]
        if op == 5:  # splice with another valid encoding
            other = self._seed()
            return data[: self._int(n + 1)] + other[self._int(len(other) + 1):]
        if op == 6:  # insert a token anywhere
            i = self._int(n + 1)
            return data[:i] + TOKENS[self._int(len(TOKENS))] + data[i:]
        if op == 7:  # replace a number with a token (NaN, 1e999, a huge int, a stamp far away, ...)
            m = self._find(_NUMBER, data)
            if m is not None:
                return data[: m.start()] + TOKENS[self._int(len(TOKENS))] + data[m.end():]
            return data + TOKENS[self._int(len(TOKENS))]
        if op == 8:  # bytes that are not UTF-8, inside a string when there is one
            m = self._find(_STRING, data)
            bad = NON_UTF8[self._int(len(NON_UTF8))]
            if m is not None:
                i = self._int(m.end() - 1, m.start() + 1)
                return data[:i] + bad + data[i:]
            return data + bad
        if op == 9:  # deep nesting around the message or inside it
            depth = self._int(3000, 10)
            if self._int(2):
                return b"[" * depth + data + b"]" * depth
            return b'{"a":' * depth + b"1" + b"}" * depth
        if op == 10:  # a huge array in place of a value
            m = self._find(_NUMBER, data)
            big = b"[" + b"0," * self._int(3000, 100) + b"0]"
            if m is not None:
                return data[: m.start()] + big + data[m.end():]
            return big
        if op == 11 and n:  # repeat a span
            i = self._int(n)
            j = min(n, i + self._int(33, 1))
            return data[:j] + data[i:j] * self._int(8, 1) + data[j:]
        if op in (12, 13):  # a field missing or an extra one; one value of the wrong kind or absurd size
            return self._edit()
        if op == 14:  # the whole thing random
            return self._bytes(self._int(300))
        # swap two bytes (reorders separators and quotes)
        if n >= 2:
            b = bytearray(data)
            i, j = self._int(n), self._int(n)
            b[i], b[j] = b[j], b[i]
            return bytes(b)
        return data + b"}"

    def _find(self, pattern: re.Pattern[bytes], data: bytes) -> re.Match[bytes] | None:
        """The first match at or after a random position (wrapping round): one search, not a scan of all."""
        return pattern.search(data, self._int(len(data) + 1)) or pattern.search(data)

    def _field_edit(self) -> dict[str, Any]:
        d = dict(self._dicts[self._int(len(self._dicts))])
        keys = list(d)
        if keys and self._int(2):
            del d[keys[self._int(len(keys))]]
        else:
            d[f"extra_{self._int(1000)}"] = self._int(10)
        return d

    def _value_edit(self) -> dict[str, Any]:
        d = dict(self._dicts[self._int(len(self._dicts))])
        keys = list(d)
        if not keys:
            return d
        k = keys[self._int(len(keys))]
        choices: list[Any] = [float("nan"), float("inf"), -float("inf"), 1e308, -1e308, -1e9, 1e12, 2**70, -(2**70),
                              None, True, "x" * self._int(300, 1), [], {}, [1.0] * self._int(300, 1), {"k": [1, 2]}]
        d[k] = choices[self._int(len(choices))]
        return d

    def one(self) -> bytes:
        data = self._seed()
        for _ in range(self._int(4, 1)):
            data = self.mutate(data)
        return data

    def __iter__(self) -> Iterator[bytes]:
        while True:
            yield self.one()


@functools.lru_cache(maxsize=64)
def fixed_cases(example: BaseModel) -> tuple[bytes, ...]:
    """Deterministic malformed payloads every target gets: empty, non-JSON, non-UTF-8, the wrong
    message, every field missing in turn, an extra field, deep nesting and huge arrays."""
    d = json.loads(encode(example))
    out = [b"", b" ", b"\x00", b"null", b"[]", b"{}", b"0", b'"x"', b"\xff\xfe\xfd", b"{" * 100000,
           b"[" * 100000 + b"]" * 100000, encode(example)[:-1], encode(example) + b"x",
           json.dumps({"schema_version": 2, **{k: v for k, v in d.items() if k != "schema_version"}}).encode(),
           json.dumps({**d, "unexpected": 1}).encode(),
           json.dumps({k: [0.0] * 20000 for k in d}).encode(),
           encode(example).replace(b'"', b"'"), encode(example).decode().encode("utf-16")]
    for k in d:
        out.append(json.dumps({kk: v for kk, v in d.items() if kk != k}).encode())
    return tuple(out)


def each_leaf(d: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    """Paths of every value in a decoded JSON message (containers and leaves)."""
    if path:
        yield path
    if isinstance(d, dict):
        for k, v in d.items():
            yield from each_leaf(v, (*path, k))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from each_leaf(v, (*path, i))


def replaced(d: Any, path: tuple[Any, ...], value: Any) -> Any:
    """A copy of ``d`` with the value at ``path`` replaced (or removed when ``value`` is ``DELETE``)."""
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(d, dict):
        out = dict(d)
        if not rest and value is DELETE:
            out.pop(head, None)
        else:
            out[head] = replaced(d[head], rest, value)
        return out
    out_l = list(d)
    if not rest and value is DELETE:
        out_l.pop(head)
    else:
        out_l[head] = replaced(d[head], rest, value)
    return out_l


DELETE = object()


@dataclass
class Tally:
    """What one fuzz target was fed and what it did with it: the figures the closing note quotes.
    ``accepted``: mutants that were valid messages again (the target acted on them, safely)."""

    target: str
    fed: int = 0
    rejected: int = 0
    accepted: int = 0
    per_key: dict[str, dict[str, int]] = field(default_factory=dict)
    notes: str = ""

    def add(self, key: str, fed: int, rejected: int, accepted: int) -> None:
        self.fed += fed
        self.rejected += rejected
        self.accepted += accepted
        k = self.per_key.setdefault(key, {"fed": 0, "rejected": 0, "accepted": 0})
        k["fed"] += fed
        k["rejected"] += rejected
        k["accepted"] += accepted

    def as_dict(self) -> dict[str, Any]:
        return {"target": self.target, "fed": self.fed, "rejected": self.rejected, "accepted": self.accepted,
                "per_key": self.per_key, "notes": self.notes}


Recorder = Callable[[Tally], None]
