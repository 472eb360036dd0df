"""Fuzzing the frame decoder and the loop behind it: whatever a message holds, only WireError comes out
of the decoder, the loop thread lives, and every message is accounted for."""

import json
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lowfc.bench.soak import MALFORMED
from lowfc.control.pipeline import LoopState
from lowfc.daemon.build import build_daemon
from lowfc.daemon.codec import FRAME_DTYPES, FrameMessage, WireError, decode_frame, encode_frame
from lowfc.daemon.zenoh_config import make_config
from lowfc.files import apply_overrides
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset
from tests.net import free_endpoint, wait_for

KEYS = ["frame_id", "shape", "dtype", "t_acq_ns", "exposure_s", "dm_command_id", "dm_command_epoch", "camera",
        "camera_epoch"]
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(2**70), max_value=2**70) | st.floats(allow_nan=True)
    | st.text(max_size=20) | st.sampled_from(list(FRAME_DTYPES)),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12)


@st.composite
def attachments(draw):
    """Mostly plausible metadata with some fields wrong, or arbitrary JSON, or arbitrary bytes."""
    kind = draw(st.sampled_from(["fields", "fields", "fields", "json", "bytes"]))
    if kind == "bytes":
        return draw(st.binary(max_size=200))
    if kind == "json":
        return json.dumps(draw(json_values), allow_nan=True).encode()
    meta = {"frame_id": 1, "shape": [8, 8], "dtype": "uint16", "t_acq_ns": 10, "exposure_s": 0.1}
    for key in draw(st.lists(st.sampled_from(KEYS), max_size=4)):
        if draw(st.booleans()):
            meta.pop(key, None)
        else:
            meta[key] = draw(json_values)
    return json.dumps(meta, allow_nan=True).encode()


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(payload=st.binary(max_size=600), attachment=attachments())
def test_the_decoder_raises_only_wire_errors(payload, attachment):
    try:
        msg = decode_frame(payload, attachment)
    except WireError as e:
        assert e.reason and str(e)
        return
    assert isinstance(msg, FrameMessage)
    assert msg.image.shape == tuple(json.loads(attachment)["shape"]) and msg.image.dtype.name in FRAME_DTYPES
    assert 0 <= msg.frame_id < 2**63 and 0 <= msg.t_acq_ns < 2**63 and np.isfinite(msg.exposure_s)


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_the_malformed_catalogue_is_refused_with_a_reason(name):
    payload, att = MALFORMED[name](np.ones((64, 64), np.uint16), 7)
    with pytest.raises(WireError) as e:
        decode_frame(payload, att)
    assert len(str(e.value)) < 300


def test_thousands_of_random_messages_through_the_loop_thread_all_accounted_for():
    """Seeded random messages (mutated real frames and attachments, garbage) straight into the daemon's
    mailbox, as Zenoh's callback puts them: the loop thread lives, no fault, every one counted once."""
    cfg = apply_overrides(get_preset("keck-nirc2-k"), ["detector.photons_per_frame=1e8"])
    inst = Instrument(cfg, seed=0)
    daemon = build_daemon("fuzz", inst, make_config(listen=[free_endpoint()], connect=[]))
    rng = np.random.default_rng(1)
    good = inst.frame()
    n = 4000
    with daemon:
        with daemon.lock:
            daemon.pipeline.set_state(LoopState.CLOSED)
        for k in range(1, n + 1):
            daemon._slot.put((*_message(rng, good, k), time.perf_counter_ns()))
            if k % 50 == 0:  # let the loop take some (latest wins drops the others, and counts them)
                time.sleep(0.002)
        assert wait_for(lambda: daemon.status()["frames_pending"] == 0, timeout=60)
        st_ = daemon.status()
        assert daemon._thread.is_alive() and daemon.health()["ok"] and st_["loop"]["faults"] == 0, st_["loop"]
        assert st_["frames_received"] == n == st_["frames_in"] + st_["dropped"]
        assert st_["frames_in"] == st_["frames_accepted"] + sum(st_["rejected"].values())
        assert st_["frames_in"] > 100 and len(st_["rejected"]) >= 5, st_["rejected"]


def _message(rng, good: np.ndarray, k: int) -> tuple[bytes, bytes | None]:
    payload, att = encode_frame(good, k, time.time_ns(), 0.01)
    r = rng.random()
    if r < 0.2:  # a good frame
        return payload, att
    if r < 0.4:  # flipped bytes in the attachment
        b = bytearray(att)
        for i in rng.integers(0, len(b), rng.integers(1, 4)):
            b[i] = rng.integers(0, 256)
        return payload, bytes(b)
    if r < 0.6:  # a field replaced
        meta = json.loads(att)
        meta[rng.choice(KEYS)] = [None, -1, 2**64, "x", [1], {"a": 1}, 1e308, True][rng.integers(8)]
        return payload, json.dumps(meta).encode()
    if r < 0.8:  # the payload cut, extended or its pixels scrambled
        choice = rng.integers(3)
        if choice == 0:
            return payload[: rng.integers(0, len(payload))], att
        if choice == 1:
            return payload + bytes(rng.integers(1, 9)), att
        return rng.permutation(np.frombuffer(payload, np.uint8)).tobytes(), att
    return bytes(rng.integers(0, 256, rng.integers(0, 64), dtype=np.uint8)), (
        None if rng.random() < 0.3 else bytes(rng.integers(0, 256, rng.integers(0, 64), dtype=np.uint8)))
