"""Sealed JSON control samples: what verifies, and every way of not verifying."""

import json
import time

import pytest

from wire.json_seal import NEW_KEY_WINDOW_NS, JsonSeal, canonical

KEY, OTHER = bytes(range(32)), bytes(range(1, 33))
CLOCK, STATUS_1, STATUS_2 = "lbdsil/s/clock", "lbdsil/s/runtime/1/status", "lbdsil/s/runtime/2/status"


def test_a_sealed_sample_opens_with_the_key_and_stays_plain_json():
    tx, rx = JsonSeal(KEY), JsonSeal(KEY)
    data = tx.seal(CLOCK, {"slot": 3, "clock": "x10", "sim_time_s": 3.0})
    plain = json.loads(data)  # a reader without the key parses it and may ignore the seal
    assert plain["slot"] == 3 and set(plain["_seal"]) == {"n", "mac"}
    assert rx.open(CLOCK, data) == {"slot": 3, "clock": "x10", "sim_time_s": 3.0}
    assert rx.rejected == {"unsigned": 0, "bad_seal": 0, "replay": 0}


def test_without_a_key_samples_are_plain_json_and_taken_as_they_are():
    assert JsonSeal(None).seal(CLOCK, {"slot": 1}) == json.dumps({"slot": 1}).encode()
    rx = JsonSeal(None)
    assert rx.open(CLOCK, b'{"slot": 2}') == {"slot": 2}
    assert rx.open(CLOCK, b"[1, 2]") is None and rx.open(CLOCK, b"junk") is None


def test_unsigned_forged_moved_and_replayed_samples_are_refused_and_counted():
    tx, rx = JsonSeal(KEY), JsonSeal(KEY)
    good = tx.seal(STATUS_1, {"phase": "MISSION", "slot": 7})
    assert rx.open(STATUS_1, b'{"phase": "MISSION", "slot": 7}') is None  # no seal
    assert rx.open(STATUS_1, JsonSeal(OTHER).seal(STATUS_1, {"phase": "MISSION"})) is None  # another key
    assert rx.open(STATUS_2, good) is None  # runtime 1's status put on runtime 2's key
    doc = json.loads(good)
    doc["slot"] = 8  # a field changed after sealing
    assert rx.open(STATUS_1, json.dumps(doc).encode()) is None
    assert rx.rejected == {"unsigned": 1, "bad_seal": 3, "replay": 0}
    assert rx.open(STATUS_1, good) == {"phase": "MISSION", "slot": 7}
    assert rx.open(STATUS_1, good) is None  # the same sample again
    newer = tx.seal(STATUS_1, {"phase": "MISSION", "slot": 8})
    assert rx.open(STATUS_1, newer)["slot"] == 8
    assert rx.rejected["replay"] == 1


def test_a_sample_from_an_earlier_session_with_the_same_key_is_a_replay(monkeypatch):
    old = JsonSeal(KEY)
    monkeypatch.setattr(time, "time_ns", lambda: 10**18)
    recorded = old.seal(CLOCK, {"slot": 5})
    monkeypatch.setattr(time, "time_ns", lambda: 10**18 + NEW_KEY_WINDOW_NS + 1)
    rx = JsonSeal(KEY)  # a new session's reader: first sample of the key
    assert rx.open(CLOCK, recorded) is None and rx.rejected["replay"] == 1
    assert rx.open(CLOCK, JsonSeal(KEY).seal(CLOCK, {"slot": 0})) == {"slot": 0}


@pytest.mark.parametrize(
    "seal",
    [{"n": "1", "mac": "00"}, {"n": True, "mac": "00"}, {"n": 1}, [], None, {"n": 2**63, "mac": "00"}, {"n": -5, "mac": "00"}],
)
def test_malformed_seals_are_unsigned(seal):
    rx = JsonSeal(KEY)
    assert rx.open(CLOCK, json.dumps({"slot": 1, "_seal": seal}).encode()) is None
    assert rx.rejected["unsigned"] == 1


def test_counters_grow_within_one_sender_and_the_canonical_form_is_key_order_free():
    tx = JsonSeal(KEY)
    ns = [json.loads(tx.seal(CLOCK, {"slot": k}))["_seal"]["n"] for k in range(50)]
    assert ns == sorted(set(ns))
    assert canonical({"b": 1, "a": [1.5, None]}) == canonical({"a": [1.5, None], "b": 1}) == b'{"a":[1.5,null],"b":1}'


def test_the_stateless_screen_passes_sealed_samples_only_and_keeps_no_state():
    tx, rx = JsonSeal(KEY), JsonSeal(KEY)
    data = tx.seal(CLOCK, {"slot": 1})
    assert rx.authentic(CLOCK, data) and rx.authentic(CLOCK, data)  # no replay state
    assert not rx.authentic(STATUS_1, data) and not rx.authentic(CLOCK, b'{"slot": 1}')
    assert not rx.authentic(CLOCK, b"junk") and not rx.authentic(CLOCK, b"[]")
    assert rx.open(CLOCK, data) == {"slot": 1}  # the screen did not consume it
    assert JsonSeal(None).authentic(CLOCK, b"anything")


@pytest.mark.parametrize("key", [KEY, None], ids=["keyed", "keyless"])
@pytest.mark.parametrize("depth", [900, 20_000])
def test_json_nested_too_deep_is_refused_not_raised(key, depth):
    """Some thousand `[` make json's decoder raise RecursionError, which is not a ValueError: a sample
    like that is refused as not JSON, and an object nested as deep as the decoder allows, sealed or
    not, neither raises."""
    rx = JsonSeal(key)
    nested = b"[" * depth + b"]" * depth
    seal = b', "_seal": {"n": 1, "mac": "00"}' if key else b""
    for data in (b"[" * depth, nested, b'{"x": ' + nested + seal + b"}"):
        assert rx.open(CLOCK, data) is None or (key is None and depth == 900)
        assert rx.authentic(CLOCK, data) is (key is None)
