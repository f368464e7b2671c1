"""The mutation engine: mutators that damage a file's bytes, their weights, and :func:`mutate`.

Every mutator takes ``(data, rng)`` and returns new bytes; all randomness comes from the
``random.Random`` passed in, so the same rng state gives the same mutations.
"""

from __future__ import annotations

import random
import re

_NUMBER_RE = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eEdD][-+]?\d+)?")
SPECIAL_NUMBERS: tuple[bytes, ...] = (
    b"nan",
    b"NaN",
    b"inf",
    b"-inf",
    b"Infinity",
    b"1e309",
    b"-1e309",
    b"1e300",
    b"-1e300",
    b"1.7976931348623157e308",
    b"1e-320",
    b"-1",
    b"-0",
    b"0",
    b"-999999999",
    b"99999999999999999999",
    b"4294967296",
    b"-2147483649",
    b"1e18",
    b".",
    b"-",
    b"",
)


def _lines(data: bytes) -> list[bytes]:
    return data.splitlines(keepends=True)


def _flip_byte(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return bytes([rng.randrange(256)])
    b = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        k = rng.randrange(len(b))
        b[k] = b[k] ^ (1 << rng.randrange(8)) if rng.random() < 0.7 else rng.randrange(256)
    return bytes(b)


def _insert_bytes(data: bytes, rng: random.Random) -> bytes:
    k = rng.randint(0, len(data))
    pool = (
        b"\x00",
        b"\n",
        b"\r",
        b" ",
        b",",
        b"-",
        b".",
        b"e",
        b"<",
        b">",
        b"{",
        b"}",
        b"[",
        b"]",
        b'"',
        b"'",
        b":",
        b"#",
        b"\t",
        b"\xff",
        b"\xc3",
        b"&",
        b"!",
        b"*",
    )
    if rng.random() < 0.5:
        chunk = b"".join(rng.choice(pool) for _ in range(rng.randint(1, 6)))
    else:
        chunk = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
    return data[:k] + chunk + data[k:]


def _delete_bytes(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return data
    k = rng.randrange(len(data))
    n = rng.randint(1, min(64, len(data) - k))
    return data[:k] + data[k + n :]


def _delete_line(data: bytes, rng: random.Random) -> bytes:
    lines = _lines(data)
    if not lines:
        return data
    for _ in range(rng.randint(1, 3)):
        if lines:
            del lines[rng.randrange(len(lines))]
    return b"".join(lines)


def _duplicate_line(data: bytes, rng: random.Random) -> bytes:
    lines = _lines(data)
    if not lines:
        return data
    k = rng.randrange(len(lines))
    n = rng.randint(1, min(8, len(lines) - k))
    block = lines[k : k + n]
    if block and not block[-1].endswith(b"\n"):
        block = block[:-1] + [block[-1] + b"\n"]
    at = rng.randint(0, len(lines)) if rng.random() < 0.3 else k
    return b"".join(lines[:at] + block + lines[at:])


def _swap_lines(data: bytes, rng: random.Random) -> bytes:
    lines = _lines(data)
    if len(lines) < 2:
        return data
    i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
    lines[i], lines[j] = lines[j], lines[i]
    return b"".join(lines)


def _truncate(data: bytes, rng: random.Random) -> bytes:
    return data[: rng.randint(0, len(data))] if data else data


def _replace_number(data: bytes, rng: random.Random) -> bytes:
    matches = list(_NUMBER_RE.finditer(data))
    if not matches:
        return data
    out = data
    # replace from the end so earlier offsets stay valid
    for m in sorted(
        rng.sample(matches, min(len(matches), rng.randint(1, 4))), key=lambda m: -m.start()
    ):
        new = rng.choice(SPECIAL_NUMBERS)
        if rng.random() < 0.5:  # keep fixed-width columns aligned (RINEX)
            width = m.end() - m.start()
            new = new[:width].rjust(width)
        out = out[: m.start()] + new + out[m.end() :]
    return out


def _random_bytes(data: bytes, rng: random.Random) -> bytes:
    n = rng.choice((1, 16, 256, 4096))
    if rng.random() < 0.5:  # printable noise (passes "is it text" checks)
        return bytes(rng.choice(b" \n0123456789.,-+eE:#>abcGCER") for _ in range(n))
    return bytes(rng.randrange(256) for _ in range(n))


def _empty(data: bytes, rng: random.Random) -> bytes:
    return b"" if rng.random() < 0.7 else rng.choice((b"\n", b" \n\n", b"#\n", b"\x00"))


MUTATORS = {
    "flip": _flip_byte,
    "insert": _insert_bytes,
    "delete": _delete_bytes,
    "del_line": _delete_line,
    "dup_line": _duplicate_line,
    "swap_lines": _swap_lines,
    "truncate": _truncate,
    "number": _replace_number,
    "random": _random_bytes,
    "empty": _empty,
}
#: relative weights: structure-preserving mutations dominate so the readers' deeper code runs
WEIGHTS = {
    "flip": 3,
    "insert": 2,
    "delete": 2,
    "del_line": 3,
    "dup_line": 3,
    "swap_lines": 2,
    "truncate": 2,
    "number": 6,
    "random": 0.3,
    "empty": 0.2,
}


def mutate(data: bytes, rng: random.Random) -> tuple[bytes, list[str]]:
    """``data`` with 1-4 random mutations; returns (mutated bytes, names of the mutations applied)."""
    names = list(WEIGHTS)
    weights = [WEIGHTS[n] for n in names]
    applied = []
    for _ in range(rng.choice((1, 1, 1, 2, 2, 3, 4))):
        name = rng.choices(names, weights)[0]
        data = MUTATORS[name](data, rng)
        applied.append(name)
        if name in ("random", "empty"):
            break
    return data, applied
