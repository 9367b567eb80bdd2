"""Decompressing the chunks of ROS 1 bags and MCAP files, whole or cut short."""

from __future__ import annotations

import bz2
from typing import Any

from abhm_cli.ros.errors import Malformed


def decompress(data: Any, compression: str, size: int | None = None) -> bytes:
    """A whole chunk: ``compression`` none / "" (MCAP), zstd, lz4 or bz2; ``size`` the size it
    decompresses to, where known."""
    if compression in ("", "none"):
        return bytes(data)
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size or 0)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(bytes(data))
    if compression == "bz2":
        return bz2.decompress(data)
    raise Malformed(f"unsupported chunk compression {compression!r}")


def decompress_partial(data: Any, compression: str) -> bytes:
    """As much of a cut-off compressed stream as can be decoded (b"" when nothing can)."""
    try:
        if compression in ("", "none"):
            return bytes(data)
        if compression == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompressobj().decompress(bytes(data))
        if compression == "lz4":
            import lz4.frame

            return lz4.frame.LZ4FrameDecompressor().decompress(bytes(data))
        if compression == "bz2":
            return bz2.BZ2Decompressor().decompress(bytes(data))
    except Exception:  # noqa: BLE001 - nothing decodable in the cut-off part
        return b""
    return b""
