"""16-bit PNG reading at full depth, for every PNG row filter (an independent numpy encoder writes them)."""

import struct
import zlib

import numpy as np
import pytest

from polgs.interop.codecs import read_png, write_png


def _filtered_png(path, img: np.ndarray, filters) -> None:
    """A 16-bit PNG of img [H, W, C] whose row y uses filter filters[y % len(filters)] (0..4, PNG spec 9.2)."""
    H, W, C = img.shape
    rows = img.astype(">u2").reshape(H, -1).view(np.uint8).astype(np.int32)
    bpp = 2 * C
    prev = np.zeros(rows.shape[1], np.int32)
    out = []
    for y in range(H):
        r, f = rows[y], filters[y % len(filters)]
        a = np.concatenate([np.zeros(bpp, np.int32), r[:-bpp]])
        b, c = prev, np.concatenate([np.zeros(bpp, np.int32), prev[:-bpp]])
        pa, pb, pc = np.abs(b - c), np.abs(a - c), np.abs(a + b - 2 * c)
        pred = [0 * a, a, b, (a + b) >> 1, np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))][f]
        out.append(np.concatenate([[f], (r - pred) & 0xFF]).astype(np.uint8))
        prev = r
    chunk = lambda k, d: struct.pack(">I", len(d)) + k + d + struct.pack(">I", zlib.crc32(k + d))  # noqa: E731
    ihdr = struct.pack(">IIBBBBB", W, H, 16, {1: 0, 2: 4, 3: 2, 4: 6}[C], 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(np.concatenate(out).tobytes()))
                     + chunk(b"IEND", b""))


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_every_row_filter_decodes_exactly(tmp_path, channels):
    img = np.random.default_rng(channels).integers(0, 65536, (10, 7, channels)).astype(np.uint16)
    _filtered_png(tmp_path / "f.png", img, [0, 1, 2, 3, 4])
    got = read_png(tmp_path / "f.png")
    assert got.dtype == np.uint16
    np.testing.assert_array_equal(got, img)


def test_round_trip_and_bad_file(tmp_path):
    img = np.random.default_rng(0).integers(0, 65536, (5, 6, 4)).astype(np.uint16)
    write_png(tmp_path / "a.png", img)
    np.testing.assert_array_equal(read_png(tmp_path / "a.png"), img)
    write_png(tmp_path / "g.png", img[..., 0].astype(np.uint8))
    np.testing.assert_array_equal(read_png(tmp_path / "g.png"), img[..., :1].astype(np.uint8))
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 10)
    with pytest.raises(ValueError, match="bad.png"):
        read_png(tmp_path / "bad.png")
    (tmp_path / "txt.png").write_text("hello")
    with pytest.raises(ValueError, match="not a PNG"):
        read_png(tmp_path / "txt.png")
