"""Fuzzing every message type's decoder (hypothesis): random bytes, random msgpack values and
mutations of valid payloads. A decoder either returns a message of its own type or raises
DecodeError: nothing else may escape (the bus counts DecodeError as a drop)."""
from __future__ import annotations

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.common.messages import DecodeError, decode_any, message_types

TYPES = sorted(message_types().items())
import os

# per type and strategy: 3 strategies x ~17 types x 60 = ~3k payloads in `make test`;
# SAR_FUZZ_EXAMPLES=2000 (make test-all) runs ~100k
EXAMPLES = int(os.environ.get("SAR_FUZZ_EXAMPLES", "60"))

msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=20)
    | st.binary(max_size=40),
    lambda inner: st.lists(inner, max_size=8) | st.dictionaries(st.text(max_size=5), inner, max_size=5),
    max_leaves=30)


def _decode_is_safe(cls, payload: bytes) -> None:
    try:
        out = cls.decode(payload)
    except DecodeError:
        return
    assert isinstance(out, cls)
    out.encode()  # whatever decoded must encode again


@pytest.mark.parametrize("name,cls", TYPES)
@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=300))
def test_random_bytes(name, cls, data):
    _decode_is_safe(cls, data)
    try:
        decode_any(data)
    except DecodeError:
        pass


@pytest.mark.parametrize("name,cls", TYPES)
@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fields=st.lists(msgpack_values, max_size=14))
def test_random_fields_with_valid_header(name, cls, fields):
    _decode_is_safe(cls, msgpack.packb([cls.TYPE, cls.VERSION, *fields], use_bin_type=True))


@pytest.mark.parametrize("name,cls", TYPES)
@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_mutated_valid_payloads(name, cls, data):
    good = bytearray(cls().encode())
    for _ in range(data.draw(st.integers(1, 6))):
        op = data.draw(st.sampled_from(["flip", "insert", "delete", "truncate"]))
        i = data.draw(st.integers(0, max(0, len(good) - 1)))
        if op == "flip" and good:
            good[i] ^= data.draw(st.integers(1, 255))
        elif op == "insert":
            good.insert(i, data.draw(st.integers(0, 255)))
        elif op == "delete" and good:
            del good[i]
        else:
            del good[i:]
    _decode_is_safe(cls, bytes(good))
