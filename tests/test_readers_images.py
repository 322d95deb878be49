"""Frame images (OpenCV): colour PNG/JPG as RGB, 16-bit depth PNG in millimetres, resizing.

The PNGs here are written by hand (zlib + the PNG chunk layout), so channel order and the
16-bit byte order are checked against the format itself, not against OpenCV's own writer.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from lilmaps_cli.datasets.imageio import image_size, read_depth_png_mm, read_rgb
from lilmaps_cli.errors import InputFormatError


def png_bytes(arr: np.ndarray) -> bytes:
    """A PNG of ``arr``: (H, W) uint8/uint16 grey, (H, W, 3) RGB or (H, W, 4) RGBA uint8."""
    arr = np.asarray(arr)
    colour = 0 if arr.ndim == 2 else {3: 2, 4: 6}[arr.shape[2]]  # grey, RGB, RGBA
    depth = 16 if arr.dtype == np.uint16 else 8
    rows = arr.astype(">u2" if depth == 16 else "u1").reshape(arr.shape[0], -1)
    raw = b"".join(b"\x00" + r.tobytes() for r in rows)  # filter type 0 per row

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    ihdr = struct.pack(">IIBBBBB", arr.shape[1], arr.shape[0], depth, colour, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw))
            + chunk(b"IEND", b""))


RGB = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255]],
                [[10, 20, 30], [200, 100, 50], [1, 2, 3]]], np.uint8)


def test_png_colour_is_rgb_and_size_comes_from_the_header(tmp_path: Path) -> None:
    p = tmp_path / "000007.png"
    p.write_bytes(png_bytes(RGB))
    assert image_size(p, 7, "rgb") == (3, 2)
    out = read_rgb(p, 7)
    assert out.dtype == np.uint8 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, RGB)
    # alpha dropped, grey replicated
    rgba = np.concatenate([RGB, np.full((2, 3, 1), 7, np.uint8)], axis=2)
    p.write_bytes(png_bytes(rgba))
    np.testing.assert_array_equal(read_rgb(p, 7), RGB)
    p.write_bytes(png_bytes(np.array([[0, 128, 255]], np.uint8)))
    assert read_rgb(p, 7).tolist() == [[[0, 0, 0], [128, 128, 128], [255, 255, 255]]]


def test_jpg_colour_and_resizing(tmp_path: Path) -> None:
    p = tmp_path / "0.jpg"
    red = np.zeros((16, 16, 3), np.uint8)
    red[..., 2] = 255  # OpenCV writes BGR
    assert cv2.imwrite(str(p), red, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert image_size(p, 0, "color") == (16, 16)
    out = read_rgb(p, 0, "color")
    assert np.abs(out.astype(int) - [255, 0, 0]).max() <= 3
    # shrinking averages pixel areas: 2x2 blocks of a 4x4 image -> their colours
    blocks = np.kron(np.array([[0, 1], [2, 3]]), np.ones((2, 2), int))
    img = np.stack([blocks * 60, 255 - blocks * 60, np.full((4, 4), 9)], axis=2).astype(np.uint8)
    q = tmp_path / "b.png"
    q.write_bytes(png_bytes(img))
    small = read_rgb(q, 0, size=(2, 2))
    assert small[:, :, 0].tolist() == [[0, 60], [120, 180]]
    assert small[:, :, 1].tolist() == [[255, 195], [135, 75]]
    assert (small[:, :, 2] == 9).all()
    big = read_rgb(q, 0, size=(8, 6))
    assert big.shape == (6, 8, 3) and big[0, 0].tolist() == [0, 255, 9]


def test_depth_png_16_bit_millimetres(tmp_path: Path) -> None:
    p = tmp_path / "3.png"
    mm = np.array([[0, 1234, 65535], [1, 256, 999]], np.uint16)
    p.write_bytes(png_bytes(mm))
    d = read_depth_png_mm(p, 3)
    assert d.dtype == np.float32 and d.shape == (2, 3)
    np.testing.assert_allclose(d, mm / 1000.0, rtol=1e-7)
    p.write_bytes(png_bytes(mm.astype(np.uint8)))
    with pytest.raises(InputFormatError, match="16-bit millimetres, got 8-bit") as info:
        read_depth_png_mm(p, 3)
    assert (info.value.frame, info.value.field) == (3, "depth")


@pytest.mark.parametrize("content", [None, b"", b"not an image at all"])
def test_unreadable_images_name_file_frame_field(tmp_path: Path, content: bytes | None) -> None:
    p = tmp_path / "5.png"
    if content is not None:
        p.write_bytes(content)
    for call in (lambda: read_rgb(p, 5, "color"), lambda: image_size(p, 5, "color"),
                 lambda: read_depth_png_mm(p, 5, "color")):
        with pytest.raises(InputFormatError, match="cannot read") as info:
            call()
        assert (Path(info.value.path), info.value.frame, info.value.field) == (p, 5, "color")
