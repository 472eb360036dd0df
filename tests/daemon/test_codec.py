import json

import numpy as np
import pytest

from lowfc.daemon.codec import (
    CommandMessage,
    WireError,
    check_command_basis,
    decode_command,
    decode_frame,
    encode_command,
    encode_frame,
)


@pytest.mark.parametrize("dtype", ["uint16", "int32", "float32", "float64"])
def test_frames_round_trip_little_endian(dtype):
    img = (np.arange(12).reshape(3, 4) * 7).astype(dtype)
    payload, att = encode_frame(img, 5, 123, 0.01, dm_command_id=4, camera="nirc2")
    meta = json.loads(att)
    assert meta == {"frame_id": 5, "shape": [3, 4], "dtype": dtype, "t_acq_ns": 123, "exposure_s": 0.01,
                    "dm_command_id": 4, "camera": "nirc2"}
    assert payload == img.astype(np.dtype(dtype).newbyteorder("<")).tobytes()
    msg = decode_frame(payload, att)
    np.testing.assert_array_equal(msg.image, img)
    assert msg.image.dtype == np.dtype(dtype) and msg.dm_command_id == 4 and msg.camera == "nirc2"


def _att(**kw):
    meta = {"frame_id": 1, "shape": [2, 2], "dtype": "uint16", "t_acq_ns": 0, "exposure_s": 0.1}
    meta.update(kw)
    return json.dumps({k: v for k, v in meta.items() if v != "DROP"}).encode()


@pytest.mark.parametrize("payload,att,reason,msg", [
    (b"\0" * 8, None, "attachment-missing", "no attachment"),
    (b"\0" * 8, b"{not json", "attachment-malformed", "not UTF-8 JSON"),
    (b"\0" * 8, b"[1, 2]", "attachment-malformed", "JSON object"),
    (b"\0" * 8, _att(frame_id="DROP"), "attachment-malformed", "lacks 'frame_id'"),
    (b"\0" * 8, _att(frame_id=1.5), "attachment-malformed", "'frame_id' must be an integer"),
    (b"\0" * 8, _att(dtype="int8"), "dtype", "dtype 'int8' is not one of"),
    (b"\0" * 8, _att(shape=[2]), "shape", "shape must be [ny, nx]"),
    (b"\0" * 8, _att(shape=[0, 4]), "shape", "shape must be"),
    (b"\0" * 6, _att(), "size", "has 6 bytes; shape [2, 2] of uint16 needs 8"),
    (b"\0" * 8, _att(exposure_s="long"), "attachment-malformed", "'exposure_s' must be a finite number"),
])
def test_bad_frames_say_what_is_wrong(payload, att, reason, msg):
    with pytest.raises(WireError, match=msg.replace("[", r"\[").replace("]", r"\]")) as err:
        decode_frame(payload, att)
    assert err.value.reason == reason


def test_commands_round_trip():
    msg = CommandMessage(7, 41, np.linspace(-1, 1, 20), 2, "2f2f", 0.5, 99)
    payload, att = encode_command(msg)
    meta = json.loads(att)
    assert meta["kind"] == "absolute" and meta["basis"] == "zernike-noll" and meta["units"] == "rad"
    back = decode_command(payload, att)
    np.testing.assert_array_equal(back.coefficients_rad, msg.coefficients_rad)
    assert (back.command_id, back.frame_id, back.algorithm, back.gain) == (7, 41, "2f2f", 0.5)
    with pytest.raises(WireError, match="multiple of 8"):
        decode_command(payload[:-1], att)
    with pytest.raises(WireError, match="'kind' must be 'absolute'"):
        decode_command(payload, json.dumps({**meta, "kind": "delta"}).encode())


def test_a_zernike_command_is_the_bytes_it_always_was():
    msg = CommandMessage(7, 41, np.array([0.5, -0.25]), 2, "2f2f", 0.5, 99, daemon_epoch=1234)
    payload, att = encode_command(msg)
    assert payload == np.array([0.5, -0.25], "<f8").tobytes()
    assert att == (b'{"command_id": 7, "daemon_epoch": 1234, "frame_id": 41, "basis": "zernike-noll", "first_noll": 2, '
                   b'"units": "rad", "kind": "absolute", "algorithm": "2f2f", "gain": 0.5, "t_pub_ns": 99, '
                   b'"num_modes": 2}')


def test_commands_carry_their_basis_and_a_receiver_refuses_another():
    dh = CommandMessage(3, 2, np.zeros(35), 2, "ff", 0.5, 99, basis="disk-harmonics")
    payload, att = encode_command(dh)
    back = decode_command(payload, att)
    assert back.basis == "disk-harmonics" and json.loads(att)["basis"] == "disk-harmonics"
    check_command_basis(back, "disk-harmonics")  # its own basis: taken
    with pytest.raises(WireError, match="DM command 3 is in the disk-harmonics basis; this DM's modes are "
                                        "zernike-noll: refused") as err:
        check_command_basis(back, "zernike-noll")
    assert err.value.reason == "basis"
    for bad in ("zernike", "fourier", 3, None):
        with pytest.raises(WireError, match="'basis' must be one of 'zernike-noll', 'disk-harmonics', 'user', got"):
            decode_command(payload, json.dumps({**json.loads(att), "basis": bad}).encode())


def test_epochs_travel_with_frames_and_commands():
    payload, att = encode_frame(np.ones((2, 2), np.uint16), 3, 10, 0.1, dm_command_id=7, camera_epoch=11,
                                dm_command_epoch="run-b")
    msg = decode_frame(payload, att)
    assert (msg.camera_epoch, msg.dm_command_epoch, msg.dm_command_id) == (11, "run-b", 7)
    cmd = CommandMessage(4, 3, np.zeros(3), 2, "2f2f", 0.5, 99, daemon_epoch=12345)
    back = decode_command(*encode_command(cmd))
    assert back.daemon_epoch == 12345 and json.loads(encode_command(cmd)[1])["daemon_epoch"] == 12345


@pytest.mark.parametrize("att,reason,says", [
    (b"[" * 100_000, "attachment-too-large", "at most 65536"),
    (b"[" * 30_000 + b"]" * 30_000, "attachment-malformed", "RecursionError"),
    (_att(dtype=["uint16"]), "dtype", "is not one of"),
    (b'{"frame_id": ' + b"9" * 5000 + b"}", "attachment-malformed", "Exceeds the limit"),
    (_att(frame_id=2**63), "attachment-malformed", "0 .. 2^63-1"),
    (_att(frame_id=-1), "attachment-malformed", "0 .. 2^63-1"),
    (_att(exposure_s=-0.1), "attachment-malformed", ">= 0"),
    (_att(camera="x" * 300), "attachment-malformed", "at most 256"),
    (_att(camera_epoch=[1]), "attachment-malformed", "camera_epoch"),
])
def test_hostile_attachments_are_wire_errors_with_short_messages(att, reason, says):
    with pytest.raises(WireError) as e:
        decode_frame(b"\0" * 8, att)
    assert e.value.reason == reason and says in str(e.value) and len(str(e.value)) < 300
