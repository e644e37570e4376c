"""Tensors and images on the wire (shared by the client and the server; numpy and OpenCV only).

A tensor is `{"dtype": "float32", "shape": [3, 7], "data": <C-order little-endian bytes>}`.
An image is `{"camera", "encoding": "RAW"|"JPEG"|"PNG", "height", "width", "channels", "dtype",
"data"}`; the pixels are RGB uint8 HWC. JPEG and PNG are ordinary files (OpenCV works in BGR, so
the channel order is flipped around encode and decode).

Decoders check everything and raise `InvalidArgument` naming the field, e.g.
`observation.images["wrist"]: expected (128, 128, 3) uint8, got (480, 640, 3) uint8`.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from palm_client.errors import InvalidArgument, shown

# dtypes a tensor may carry; all little-endian on the wire
TENSOR_DTYPES = ("float32", "float64", "float16", "uint8", "int8", "int16", "int32", "int64", "bool")
IMAGE_ENCODINGS = ("RAW", "JPEG", "PNG")
MAX_DIMS = 8
MAX_DIM_SIZE = 2**31 - 1  # one dimension of a tensor; sizes are Python ints, so a product never wraps


# ---------------------------------------------------------------- tensors

def encode_tensor(array: np.ndarray) -> dict:
    """A numpy array as a wire tensor (C order, little-endian)."""
    a = np.asarray(array)
    if a.dtype.name not in TENSOR_DTYPES:
        raise InvalidArgument(f"tensor dtype: expected one of {TENSOR_DTYPES}, got {a.dtype.name}")
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}


def decode_tensor(t: dict, field: str) -> np.ndarray:
    """A wire tensor as a read-only numpy array; checks dtype, shape and byte length."""
    dtype, shape, data = t.get("dtype", ""), list(t.get("shape", [])), t.get("data", b"")
    if dtype not in TENSOR_DTYPES:
        raise InvalidArgument(f"{field}.dtype: expected one of {TENSOR_DTYPES}, got {shown(dtype)}")
    if len(shape) > MAX_DIMS or any(not isinstance(s, int) or isinstance(s, bool) or not 0 <= s <= MAX_DIM_SIZE
                                    for s in shape):
        raise InvalidArgument(f"{field}.shape: expected at most {MAX_DIMS} sizes in 0..{MAX_DIM_SIZE}, "
                              f"got {shown(shape)}")
    dt = np.dtype(dtype).newbyteorder("<")
    expected = dt.itemsize
    for s in shape:  # Python ints: no overflow
        expected *= s
    if len(data) != expected:
        raise InvalidArgument(f"{field}.data: shape {shape} {dtype} needs {expected} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dt).reshape(shape).astype(dtype, copy=False)


# ---------------------------------------------------------------- images

def resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize an HWC image to (height, width); area filter when shrinking, linear when growing."""
    if image.shape[:2] == (height, width):
        return image
    shrink = image.shape[0] > height or image.shape[1] > width
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


RESIZE_MODES = ("crop", "pad", "stretch")


def fit_image(image: np.ndarray, height: int, width: int, mode: str = "crop") -> np.ndarray:
    """An HWC image at (height, width), keeping its aspect ratio unless `mode` is "stretch".

    crop: centre-crop to the target's aspect ratio, then resize (the default: a 640x480 camera
    keeps its centre 480x480 for a square policy input); pad: resize to fit inside, then pad the
    borders with black; stretch: resize to the target, distorting the aspect ratio."""
    if mode not in RESIZE_MODES:
        raise ValueError(f"resize: expected one of {', '.join(RESIZE_MODES)}, got {mode!r}")
    h, w = image.shape[:2]
    if (h, w) == (height, width) or mode == "stretch":
        return resize_image(image, height, width)
    if mode == "crop":
        ch, cw = min(h, round(w * height / width)), min(w, round(h * width / height))
        y0, x0 = (h - ch) // 2, (w - cw) // 2
        return resize_image(image[y0:y0 + ch, x0:x0 + cw], height, width)
    scale = min(height / h, width / w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    out = np.zeros((height, width, *image.shape[2:]), dtype=image.dtype)
    y0, x0 = (height - nh) // 2, (width - nw) // 2
    out[y0:y0 + nh, x0:x0 + nw] = resize_image(image, nh, nw)
    return out


def encode_image(camera: str, image: np.ndarray, encoding: str = "RAW", jpeg_quality: int = 90) -> dict:
    """An RGB uint8 HWC image as a wire image record."""
    img = np.asarray(image)
    if encoding not in IMAGE_ENCODINGS:
        raise InvalidArgument(f"encoding: expected one of {IMAGE_ENCODINGS}, got {encoding!r}")
    channels = img.shape[2] if img.ndim == 3 else 1
    rec = {"camera": camera, "encoding": encoding, "height": int(img.shape[0]), "width": int(img.shape[1]),
           "channels": int(channels), "dtype": img.dtype.name}
    if encoding == "RAW":
        rec["data"] = np.ascontiguousarray(img).tobytes()
        return rec
    bgr = img[..., ::-1] if channels == 3 else img
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if encoding == "JPEG" else []
    ok, buf = cv2.imencode(".jpg" if encoding == "JPEG" else ".png", np.ascontiguousarray(bgr), params)
    if not ok:
        raise InvalidArgument(f'images["{camera}"]: OpenCV could not encode a {img.shape} {img.dtype} image as {encoding}')
    rec["data"] = buf.tobytes()
    return rec


def encoded_size(data: bytes, encoding: str) -> tuple[int, int] | None:
    """(height, width) from a PNG or JPEG header, read before any decoding; None if no header is found.

    PNG: the IHDR chunk comes first. JPEG: walk the marker segments up to the first SOFn frame header.
    Decoding only what the header declares bounds the memory a decode can take (a small file can
    declare 20000x20000 pixels: a decompression bomb)."""
    if encoding == "PNG":
        if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
            return None
        width, height = struct.unpack(">II", data[16:24])
        return height, width
    i = 2
    if data[:2] != b"\xff\xd8":
        return None
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # standalone markers, no length
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2:i + 4])
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            if i + 9 > len(data):
                return None
            height, width = struct.unpack(">HH", data[i + 5:i + 9])
            return height, width
        if length < 2:
            return None
        i += 2 + length
    return None


def decode_image(rec: dict, height: int, width: int, field: str) -> np.ndarray:
    """A wire image record as an RGB uint8 (height, width, 3) array, or a precise InvalidArgument."""
    want = f"expected ({height}, {width}, 3) uint8"
    declared = (rec.get("height", 0), rec.get("width", 0), rec.get("channels", 0))
    dtype = rec.get("dtype", "") or "uint8"
    if declared != (height, width, 3) or dtype != "uint8":
        raise InvalidArgument(f"{field}: {want}, got {shown(declared)} {str(dtype)[:32]}")
    data = rec.get("data", b"")
    encoding = rec.get("encoding", "RAW")
    if encoding == "RAW":
        need = height * width * 3
        if len(data) != need:
            raise InvalidArgument(f"{field}.data: RAW ({height}, {width}, 3) uint8 needs {need} bytes, got {len(data)}")
        return np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)
    if encoding not in ("JPEG", "PNG"):
        raise InvalidArgument(f"{field}.encoding: expected one of {IMAGE_ENCODINGS}, got {shown(encoding)}")
    header = encoded_size(data, encoding)
    if header is None:
        raise InvalidArgument(f"{field}.data: {len(data)} bytes are not a valid {encoding} file (no {encoding} header)")
    if header != (height, width):
        raise InvalidArgument(f"{field}.data: the {encoding} header declares {header[0]}x{header[1]} pixels, "
                              f"{want} (refused before decoding)")
    img = None
    if data:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InvalidArgument(f"{field}.data: {len(data)} bytes are not a valid {encoding} file")
    got_c = img.shape[2] if img.ndim == 3 else 1
    if img.shape[:2] != (height, width) or got_c != 3 or img.dtype != np.uint8:
        raise InvalidArgument(f"{field}: decoded {encoding} is {(img.shape[0], img.shape[1], got_c)} {img.dtype.name}, {want}")
    return np.ascontiguousarray(img[..., ::-1])
