"""PNG written row by row, so an image of any size needs the memory of one tile only.

8-bit greyscale, RGB or RGBA, non-interlaced (PNG specification, ISO/IEC 15948): the signature, an
IHDR chunk, the zlib stream of filtered rows split into IDAT chunks, IEND. Every row uses filter
type 2 ("up": each byte minus the byte above it, mod 256), which keeps the large uniform areas of
a map cheap to compress and needs no per-row search; the zlib level is ``PNG_COMPRESS_LEVEL``.
"""

from __future__ import annotations

import struct
import zlib
from typing import BinaryIO

import numpy as np

PNG_COMPRESS_LEVEL = 3  # zlib level: 6 (Pillow's default) took 2.5x as long on a 4 Mpixel map for 20 % smaller files


class PngWriter:
    """Write ``height`` rows of ``width`` pixels in ``mode`` (L, RGB, RGBA) to ``handle``, top row
    first, in as many ``write_rows`` calls as suit the caller; ``close`` ends the file. IDAT chunks
    hold about ``CHUNK`` bytes."""

    CHANNELS = {"L": 1, "RGB": 3, "RGBA": 4}
    COLOUR_TYPE = {"L": 0, "RGB": 2, "RGBA": 6}
    CHUNK = 1 << 20

    def __init__(self, handle: BinaryIO, width: int, height: int, mode: str) -> None:
        if mode not in self.CHANNELS:
            raise ValueError(f"PNG mode must be one of {', '.join(self.CHANNELS)}, not {mode!r}")
        if not (0 < width < 2**31 and 0 < height < 2**31):
            raise ValueError(f"PNG sides must be in [1, 2**31), not {width} x {height}")
        self.handle = handle
        self.width, self.height, self.mode = width, height, mode
        self.rows = 0
        self._previous = np.zeros(width * self.CHANNELS[mode], dtype=np.uint8)
        self._zlib = zlib.compressobj(PNG_COMPRESS_LEVEL)
        self._pending: list[bytes] = []
        self._pending_bytes = 0
        handle.write(b"\x89PNG\r\n\x1a\n")
        self._chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, self.COLOUR_TYPE[mode], 0, 0, 0))

    def _chunk(self, kind: bytes, data: bytes) -> None:
        self.handle.write(struct.pack(">I", len(data)) + kind + data
                          + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    def _emit(self, data: bytes) -> None:
        if data:
            self._pending.append(data)
            self._pending_bytes += len(data)
        if self._pending_bytes >= self.CHUNK:
            self._flush()

    def _flush(self) -> None:
        if self._pending:
            self._chunk(b"IDAT", b"".join(self._pending))
            self._pending, self._pending_bytes = [], 0

    def write_rows(self, pixels: np.ndarray) -> None:
        """Append rows (top to bottom): (rows, W) for L, (rows, W, C) for RGB / RGBA, uint8."""
        rows = np.ascontiguousarray(pixels, dtype=np.uint8).reshape(pixels.shape[0], -1)
        if rows.shape[1] != self._previous.shape[0]:
            raise ValueError(f"rows of {rows.shape[1]} bytes for a {self.width}-pixel {self.mode} PNG")
        if self.rows + rows.shape[0] > self.height:
            raise ValueError(f"more than {self.height} rows")
        if rows.shape[0] == 0:
            return
        above = np.concatenate([self._previous[None, :], rows[:-1]])
        filtered = np.empty((rows.shape[0], rows.shape[1] + 1), dtype=np.uint8)
        filtered[:, 0] = 2  # filter type "up": each byte minus the byte above it (mod 256)
        np.subtract(rows, above, out=filtered[:, 1:])
        self._emit(self._zlib.compress(filtered.tobytes()))
        self._previous = rows[-1].copy()
        self.rows += rows.shape[0]

    def close(self) -> None:
        if self.rows != self.height:
            raise ValueError(f"{self.rows} of {self.height} PNG rows written")
        self._emit(self._zlib.flush())
        self._flush()
        self._chunk(b"IEND", b"")
