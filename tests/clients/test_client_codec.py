"""Codecs and the wire form: tensors, images (RGB kept through JPEG/PNG), proto <-> dict <-> msgpack."""

import cv2
import msgpack
import numpy as np
import pytest

from palm_client import codec, wire
from palm_client.errors import InvalidArgument, from_code, NotFound
from palm_client.proto.palm.v1 import policy_pb2 as pb


@pytest.mark.parametrize("dtype", codec.TENSOR_DTYPES)
def test_tensor_round_trip(dtype):
    a = (np.arange(24).reshape(2, 3, 4) % 2 == 0) if dtype == "bool" else np.arange(24, dtype=dtype).reshape(2, 3, 4)
    t = codec.encode_tensor(a)
    assert t["dtype"] == dtype and t["shape"] == [2, 3, 4]
    np.testing.assert_array_equal(codec.decode_tensor(t, "x"), a)


def test_tensor_is_little_endian_and_checked():
    big = np.arange(3, dtype=">f4")
    t = codec.encode_tensor(big)
    assert t["data"] == np.arange(3, dtype="<f4").tobytes()
    with pytest.raises(InvalidArgument, match=r"x.dtype: expected one of .* got 'complex64'"):
        codec.decode_tensor({"dtype": "complex64", "shape": [1], "data": b"\x00" * 8}, "x")
    with pytest.raises(InvalidArgument, match=r"x.shape: expected at most 8 sizes in 0..2147483647, got \[-1\]"):
        codec.decode_tensor({"dtype": "uint8", "shape": [-1], "data": b""}, "x")
    with pytest.raises(InvalidArgument, match="x.data: shape \\[2\\] float32 needs 8 bytes, got 3"):
        codec.decode_tensor({"dtype": "float32", "shape": [2], "data": b"abc"}, "x")


def test_png_round_trip_is_exact_and_stays_rgb():
    img = np.zeros((16, 16, 3), np.uint8)
    img[..., 0] = 255  # pure red, RGB
    rec = codec.encode_image("base", img, "PNG")
    assert cv2.imdecode(np.frombuffer(rec["data"], np.uint8), cv2.IMREAD_COLOR)[0, 0].tolist() == [0, 0, 255]  # BGR file view
    np.testing.assert_array_equal(codec.decode_image(rec, 16, 16, "img"), img)
    raw = codec.encode_image("base", img, "RAW")
    np.testing.assert_array_equal(codec.decode_image(raw, 16, 16, "img"), img)


def test_resize_to_the_advertised_size():
    img = np.full((480, 640, 3), 7, np.uint8)
    out = codec.resize_image(img, 128, 128)
    assert out.shape == (128, 128, 3) and int(out.mean()) == 7
    assert codec.resize_image(out, 128, 128) is out


def test_wire_round_trip_keeps_optional_fields_absent():
    msg = pb.ResetRequest(instruction="go", subtasks=["a", "b"], seed=0)
    d = wire.to_dict(msg)
    assert d == {"instruction": "go", "subtasks": ["a", "b"], "seed": 0}  # seed=0 is set, episode_id is not
    assert wire.from_dict(d, pb.ResetRequest) == msg
    img = {"camera": "base", "encoding": "PNG", "height": 1, "width": 2, "channels": 3, "dtype": "uint8", "data": b"x"}
    act = {"episode_id": "e", "seq": 3, "observation": {"images": [img], "state": {"dtype": "float32", "shape": [7],
                                                                                   "data": b""}}}
    back = wire.to_dict(wire.from_dict(act, pb.ActRequest))
    assert back == act
    assert wire.normalize(msgpack.unpackb(msgpack.packb(act)), pb.ActRequest.DESCRIPTOR, "params") == back


def test_normalize_fills_defaults_and_names_bad_paths():
    d = wire.normalize({"episode_id": "e", "observation": {"images": [{"encoding": 2}]}}, pb.ActRequest.DESCRIPTOR, "p")
    assert d["seq"] == 0 and "deadline_ms" not in d
    assert d["observation"]["images"][0]["encoding"] == "JPEG" and d["observation"]["images"][0]["height"] == 0
    assert "state" not in d["observation"]
    with pytest.raises(InvalidArgument, match=r"p.observation.images\[0\].height: expected non-negative int, got bool"):
        wire.normalize({"observation": {"images": [{"height": True}]}}, pb.ActRequest.DESCRIPTOR, "p")
    with pytest.raises(InvalidArgument, match=r"p.deadline_ms: expected non-negative int, got float"):
        wire.normalize({"deadline_ms": 1.5}, pb.ActRequest.DESCRIPTOR, "p")


def test_errors_keep_code_and_message():
    err = from_code("NOT_FOUND", "episode_id: 'x' was never opened")
    assert isinstance(err, NotFound) and err.code == "NOT_FOUND" and str(err).startswith("NOT_FOUND: episode_id")
    other = from_code("DATA_LOSS", "disk")
    assert other.code == "DATA_LOSS" and str(other) == "DATA_LOSS: disk"


def test_committed_stubs_match_the_proto(tmp_path):
    """protos/ changed without `bash scripts/gen_protos.sh`? Then this fails."""
    from pathlib import Path

    pytest.importorskip("grpc_tools")
    from grpc_tools import protoc

    root = Path(__file__).resolve().parents[2]
    assert protoc.main(["protoc", f"-I{root / 'protos'}", f"--python_out={tmp_path}",
                        str(root / "protos" / "palm" / "v1" / "policy.proto")]) == 0
    fresh = (tmp_path / "palm" / "v1" / "policy_pb2.py").read_text()
    committed = (root / "client" / "palm_client" / "proto" / "palm" / "v1" / "policy_pb2.py").read_text()
    assert fresh == committed


def test_fit_image_keeps_the_aspect_ratio_unless_told_to_stretch():
    from palm_client.codec import fit_image

    img = np.zeros((480, 640, 3), np.uint8)
    img[:, 80:560] = 200  # the centre 480x480 square is bright, the side bands dark
    crop = fit_image(img, 128, 128)  # the default: centre-crop, then resize
    assert crop.shape == (128, 128, 3) and crop.min() == 200
    pad = fit_image(img, 128, 128, "pad")  # the whole frame inside, black bars above and below
    assert pad.shape == (128, 128, 3) and pad[:10].max() == 0 and pad[-10:].max() == 0 and pad[64, 64, 0] == 200
    stretch = fit_image(img, 128, 128, "stretch")
    assert stretch.shape == (128, 128, 3) and stretch[:, :10].max() < 100  # the dark bands squeezed in
    with pytest.raises(ValueError, match="resize: expected one of crop, pad, stretch"):
        fit_image(img, 128, 128, "zoom")
