"""Pixel formats: camera encodings in, RGB arrays out, and the lossless codec of the frames store.

Everything here is a pure function on bytes and arrays, so readers stay I/O-only and the
per-frame work can run on a thread pool (OpenCV, Pillow and large NumPy ops release the GIL).
"""

from __future__ import annotations

import io

import cv2
import numpy as np
from PIL import Image

from pipeline.errors import PipelineError

# B-Human converts YUV to RGB with full-range BT.601 in 16.16 fixed point
# (Tools/ColorModelConversions.h): R = Y + 1.402 V', G = Y - 0.344 U' - 0.714 V', B = Y + 1.772 U'.
# The factors are truncated to integers as C++ does with int(1.402f * (1 << 16)).
_SHIFT = 16
_R_V = int(1.402 * (1 << _SHIFT))
_G_U = int(0.344 * (1 << _SHIFT))
_G_V = int(0.714 * (1 << _SHIFT))
_B_U = int(1.772 * (1 << _SHIFT))

# Raw encodings as named by foxglove.RawImage and ROS 2 sensor_msgs/Image.
YUYV_NAMES = {"yuyv", "yuv422_yuy2", "yuy2"}
UYVY_NAMES = {"uyvy", "yuv422"}  # ROS 2 "yuv422" is UYVY byte order
RAW_ENCODINGS = YUYV_NAMES | UYVY_NAMES | {"rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8uc1", "8uc3"}
COMPRESSED_FORMATS = {"jpeg", "jpg", "png", "webp", "bmp", "tiff"}


class FrameError(PipelineError):
    """One frame's payload cannot be decoded; extraction skips and counts it."""


def yuyv_to_rgb(yuyv: np.ndarray) -> np.ndarray:
    """Full-range BT.601 as B-Human computes it. ``yuyv``: (rows, pairs, 4) bytes Y0 U Y1 V."""
    if yuyv.ndim != 3 or yuyv.shape[2] != 4:
        raise FrameError(f"YUYV data must be (rows, pairs, 4), got shape {yuyv.shape}")
    rows, pairs, _ = yuyv.shape
    y = yuyv[:, :, 0::2].astype(np.int32)  # Y0, Y1 of each pair: (rows, pairs, 2)
    u = yuyv[:, :, 1:2].astype(np.int32) - 128
    v = yuyv[:, :, 3:4].astype(np.int32) - 128
    rgb = np.empty((rows, pairs, 2, 3), np.int32)
    rgb[..., 0] = y + ((_R_V * v) >> _SHIFT)
    rgb[..., 1] = y - ((_G_U * u + _G_V * v) >> _SHIFT)
    rgb[..., 2] = y + ((_B_U * u) >> _SHIFT)
    np.clip(rgb, 0, 255, out=rgb)
    return rgb.astype(np.uint8).reshape(rows, pairs * 2, 3)


def rgb_to_yuyv(rgb: np.ndarray) -> np.ndarray:
    """Full-range BT.601 RGB -> YUYV (rows, pairs, 4), chroma averaged over each pixel pair.

    The inverse the camera driver applies; used by the log writers (simulator, fixtures).
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[1] % 2:
        raise ValueError(f"RGB image must be (H, even W, 3), got {rgb.shape}")
    f = rgb.astype(np.float32)
    y = 0.299 * f[..., 0] + 0.587 * f[..., 1] + 0.114 * f[..., 2]
    u = (f[..., 2] - y) * 0.5643 + 128.0
    v = (f[..., 0] - y) * 0.7133 + 128.0
    rows, width = y.shape
    out = np.empty((rows, width // 2, 4), np.float32)
    out[..., 0] = y[:, 0::2]
    out[..., 1] = 0.5 * (u[:, 0::2] + u[:, 1::2])
    out[..., 2] = y[:, 1::2]
    out[..., 3] = 0.5 * (v[:, 0::2] + v[:, 1::2])
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def decode_bhuman_jpeg(data: bytes, pairs: int, rows: int) -> np.ndarray:
    """B-Human ``JPEGImage``: a CMYK JPEG of ``pairs`` x ``rows`` whose four channels hold Y0 U Y1 V.

    libjpeg writes CMYK with an Adobe marker, so Pillow hands back inverted samples
    (Adobe convention): the stored bytes are ``255 - pixel``. OpenCV would convert CMYK to
    BGR and destroy the data, hence Pillow.
    """
    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.mode != "CMYK":
                raise FrameError(f"B-Human JPEGImage must be a 4-channel JPEG, got mode {im.mode}")
            if im.size != (pairs, rows):
                raise FrameError(f"JPEG is {im.size[0]}x{im.size[1]}, header says {pairs}x{rows}")
            check_decoded_size(pairs, rows, 4, len(data))
            packed = 255 - np.asarray(im)
    except FrameError:
        raise
    except Exception as exc:  # Pillow raises OSError/SyntaxError/ValueError on corrupt streams
        raise FrameError(f"corrupt JPEG payload ({exc})") from exc
    return yuyv_to_rgb(packed)


def encode_bhuman_jpeg(rgb: np.ndarray, quality: int = 75) -> bytes:
    """Inverse of :func:`decode_bhuman_jpeg`, as the robot's ``JPEGImage`` does it (quality 75)."""
    packed = rgb_to_yuyv(rgb)
    buf = io.BytesIO()
    # Pillow writes CMYK inverted (Adobe convention); libjpeg on the robot writes raw samples
    # with the Adobe marker. Handing Pillow the complement stores the raw samples.
    Image.fromarray(255 - packed, mode="CMYK").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def decode_raw(data: bytes, encoding: str, width: int, height: int, step: int = 0) -> np.ndarray:
    """Uncompressed pixel buffer (foxglove.RawImage / sensor_msgs/Image) -> RGB."""
    enc = encoding.lower()
    channels = {"rgb8": 3, "bgr8": 3, "8uc3": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1}
    bytes_per_px = 2 if enc in YUYV_NAMES | UYVY_NAMES else channels.get(enc)
    if bytes_per_px is None:
        raise FrameError(f"unsupported raw encoding {encoding!r} (known: {sorted(RAW_ENCODINGS)})")
    if width <= 0 or height <= 0:
        raise FrameError(f"impossible image size {width}x{height}")
    row_bytes = width * bytes_per_px
    step = step or row_bytes
    if height == 1:  # one row: the step (padding to a next row) is never used, however big it says it is
        step = row_bytes
    if step < row_bytes or len(data) < step * (height - 1) + row_bytes:
        raise FrameError(
            f"{encoding} {width}x{height} with step {step} needs {step * height} bytes, got {len(data)}"
        )
    buf = np.frombuffer(data, np.uint8, count=min(len(data), step * height))
    if buf.size < step * height:  # last row may omit its padding
        buf = np.concatenate([buf, np.zeros(step * height - buf.size, np.uint8)])
    rows = buf.reshape(height, step)[:, :row_bytes]
    if enc in YUYV_NAMES | UYVY_NAMES:
        if width % 2:
            raise FrameError(f"YUV 4:2:2 width must be even, got {width}")
        quads = rows.reshape(height, width // 2, 4)
        if enc in UYVY_NAMES:
            quads = quads[:, :, [1, 0, 3, 2]]
        return yuyv_to_rgb(np.ascontiguousarray(quads))
    px = rows.reshape(height, width, bytes_per_px)
    if enc in ("rgb8", "8uc3"):
        return np.ascontiguousarray(px)
    if enc == "bgr8":
        return np.ascontiguousarray(px[:, :, ::-1])
    if enc == "rgba8":
        return np.ascontiguousarray(px[:, :, :3])
    if enc == "bgra8":
        return np.ascontiguousarray(px[:, :, 2::-1])
    return np.repeat(px, 3, axis=2)  # mono8


# A compressed image may claim at most this many decoded bytes (RGB) plus DECODED_PER_BYTE per
# byte of the file: far more than any camera frame needs (deflate, the best of these codecs on a
# flat image, packs 1032 bytes into one), far less than the gigabytes a damaged header can claim
# in a few bytes, which OpenCV would allocate before finding the data missing.
DECODED_BASE = 64 << 20
DECODED_PER_BYTE = 1100


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG / PNG / WebP / BMP / TIFF header, without decoding; None where
    Pillow does not recognise the header (OpenCV may still decode it)."""
    try:
        with Image.open(io.BytesIO(data)) as im:  # reads the header only
            return im.size
    except Image.DecompressionBombError as exc:
        raise FrameError(f"image header claims an impossible size ({exc})") from exc
    except Exception:  # noqa: BLE001 - UnidentifiedImageError, or any error of a header Pillow cannot parse
        return None


def check_decoded_size(width: int, height: int, channels: int, data_len: int) -> None:
    """FrameError where ``data_len`` bytes claim a decoded image out of proportion to them."""
    needed = width * height * channels
    if width <= 0 or height <= 0 or needed > DECODED_BASE + DECODED_PER_BYTE * data_len:
        raise FrameError(f"image header claims {width}x{height} pixels from {data_len} bytes of data: damaged")


def decode_compressed(data: bytes) -> np.ndarray:
    """JPEG / PNG / WebP bytes -> RGB (OpenCV, EXIF orientation applied as annotation tools do)."""
    size = image_size(data) if data else None
    if size is not None:
        check_decoded_size(size[0], size[1], 3, len(data))
    try:
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    except cv2.error as exc:
        raise FrameError(f"cannot decode compressed image ({len(data)} bytes): {exc}") from exc
    if arr is None:
        raise FrameError(f"cannot decode compressed image ({len(data)} bytes)")
    return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)


def encode_compressed(rgb: np.ndarray, fmt: str = "jpeg", quality: int = 90) -> bytes:
    """RGB -> JPEG / PNG / WebP bytes (writers and fixtures)."""
    ext = {"jpeg": ".jpg", "jpg": ".jpg", "png": ".png", "webp": ".webp"}[fmt]
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if ext == ".jpg" else []
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"OpenCV could not encode {fmt}")
    return buf.tobytes()


# --- lossless codec of the frames store -------------------------------------------------------
# Chosen by benchmarks/extract.py (docs/benchmarks.md): PNG at compression level 1 encodes a 640x480
# frame in a few ms, is readable by every tool, and is about as small as WebP lossless, which
# costs 10x more to encode.
STORE_CODECS = ("png", "webp", "zstd")


def encode_lossless(rgb: np.ndarray, codec: str = "png", level: int = 1) -> bytes:
    if codec == "png":
        ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, level])
    elif codec == "webp":
        ok, buf = cv2.imencode(".webp", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_WEBP_QUALITY, 101])
    elif codec == "zstd":
        import zstandard

        return zstandard.ZstdCompressor(level=level).compress(np.ascontiguousarray(rgb).tobytes())
    else:
        raise ValueError(f"unknown store codec {codec!r} (known: {STORE_CODECS})")
    if not ok:
        raise ValueError(f"OpenCV could not encode {codec}")
    return buf.tobytes()


def decode_lossless(data: bytes, codec: str, width: int, height: int) -> np.ndarray:
    if codec == "zstd":
        import zstandard

        raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=width * height * 3)
        return np.frombuffer(raw, np.uint8).reshape(height, width, 3)
    if codec not in STORE_CODECS:
        raise ValueError(f"unknown store codec {codec!r} (known: {STORE_CODECS})")
    return decode_compressed(data)
