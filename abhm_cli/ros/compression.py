"""Decompressing the chunks of ROS 1 bags and MCAP files, whole or cut short.

Whatever a codec raises on damaged data (zstandard's ZstdError, lz4's RuntimeError, bz2's OSError)
comes out as ``Malformed``: damage like any other (abhm_cli/ros/errors.py), whichever container
it is in. A chunk never decompresses to more than the size its header gives.
"""

from __future__ import annotations

import bz2
from typing import Any

from abhm_cli.ros.errors import Malformed, describe

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


def decompress(data: Any, compression: str, size: int | None = None) -> bytes:
    """A whole chunk: ``compression`` none / "" (MCAP), zstd, lz4 or bz2; ``size`` the size it
    decompresses to, where the container records it (the output stops there: more is damage)."""
    if compression in ("", "none"):
        return bytes(data)
    if compression not in ("zstd", "lz4", "bz2"):
        raise Malformed(f"unsupported chunk compression {compression!r}")
    try:
        out = _decompress(data, compression, size)
    except Malformed:
        raise
    except Exception as exc:  # noqa: BLE001 - every codec has its own error types
        raise Malformed(f"its {compression} data does not decompress ({describe(exc)})") from None
    if size is not None and len(out) != size:
        raise Malformed(f"it decompresses to {len(out)} bytes, not the {size} its header gives")
    return out


def _decompress(data: Any, compression: str, size: int | None) -> bytes:
    if compression == "zstd":
        import zstandard

        if bytes(data[:4]) != ZSTD_MAGIC:
            raise Malformed("its zstd data does not start with a zstd frame")
        if size is None:
            return zstandard.ZstdDecompressor().decompress(data)
        try:
            claimed = zstandard.frame_content_size(bytes(data[:18]))  # the frame header's, -1 when absent
        except zstandard.ZstdError:
            claimed = -1  # no frame header: decompress says what is wrong
        if claimed > size:
            raise Malformed(f"its zstd frame claims {claimed} bytes, not the {size} its header gives")
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        if size is None:
            return lz4.frame.decompress(bytes(data))
        decoder: Any = lz4.frame.LZ4FrameDecompressor()
    elif size is None:
        return bz2.decompress(data)
    else:
        decoder = bz2.BZ2Decompressor()
    out = decoder.decompress(bytes(data), max_length=size + 1)  # one byte more tells a longer stream
    if not decoder.eof:  # its end (and checksum) not reached: cut short, or longer than it should be
        raise Malformed(f"its {compression} data does not end where it should (after {size} bytes)")
    return bytes(out)


def decompress_partial(data: Any, compression: str, size: int | None = None) -> bytes:
    """As much of a cut-off compressed stream as can be decoded (b"" when nothing can), at most
    ``size`` bytes where known."""
    limit = -1 if size is None else size
    try:
        if compression in ("", "none"):
            return bytes(data)
        if compression == "zstd":
            import zstandard

            out = zstandard.ZstdDecompressor().decompressobj().decompress(bytes(data))
            return out if size is None else out[:size]
        if compression == "lz4":
            import lz4.frame

            return lz4.frame.LZ4FrameDecompressor().decompress(bytes(data), max_length=limit)
        if compression == "bz2":
            return bz2.BZ2Decompressor().decompress(bytes(data), max_length=limit)
    except Exception:  # noqa: BLE001 - nothing decodable in the cut-off part
        return b""
    return b""
