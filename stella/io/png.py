"""PNG files at the ``images/`` boundary: whole-file checks and the text chunk that records what
an image was made from.

:func:`png_info` walks every chunk of a PNG (signature, lengths, CRC-32 of each chunk, ``IHDR``
first, ``IEND`` last and at the end of the file) without decoding the pixels, so a 0-byte,
truncated or overwritten file is named with its problem and never handed to libpng (which would
print its own ``libpng error:`` line to stderr). :func:`with_text` adds a ``tEXt`` chunk after
``IHDR``: ``datagen render`` stores each image's fingerprint there, so that the record travels
with the image and is replaced atomically with it.
"""

from __future__ import annotations

import dataclasses
import os
import struct
import zlib
from pathlib import Path

SIGNATURE = b"\x89PNG\r\n\x1a\n"


@dataclasses.dataclass(frozen=True)
class PngInfo:
    """Header and text chunks of a structurally whole PNG."""

    width_px: int
    height_px: int
    bit_depth: int
    colour_type: int  # 0 greyscale, 2 RGB, 3 palette, 4 grey + alpha, 6 RGBA
    text: dict[str, str]


class PngProblem(ValueError):
    """The file is not a whole PNG; the message says why (one line)."""


def png_info(source: str | os.PathLike | bytes) -> PngInfo:
    """Check a PNG's structure; return its header and ``tEXt`` chunks.

    Raises
    ------
    PngProblem : empty file, not a PNG, truncated, a chunk whose CRC does not match, no ``IHDR``
        first or no ``IEND`` at the end.
    """
    data = source if isinstance(source, bytes) else Path(source).read_bytes()
    if not data:
        raise PngProblem("empty file (0 bytes)")
    if not data.startswith(SIGNATURE):
        raise PngProblem("not a PNG file (no PNG signature)")
    offset, header, text, ended = len(SIGNATURE), None, {}, False
    while offset < len(data):
        if offset + 12 > len(data):
            raise PngProblem(f"truncated PNG ({len(data)} bytes, a chunk header cut off)")
        length, kind = struct.unpack(">I4s", data[offset:offset + 8])
        end = offset + 12 + length
        if end > len(data):
            raise PngProblem(f"truncated PNG ({len(data)} bytes, chunk {kind!r} needs {end})")
        body = data[offset + 8:offset + 8 + length]
        (crc,) = struct.unpack(">I", data[end - 4:end])
        if zlib.crc32(kind + body) & 0xFFFFFFFF != crc:
            raise PngProblem(f"corrupt PNG (chunk {kind.decode('latin-1')!r} at byte {offset} fails its CRC)")
        if header is None and kind != b"IHDR":
            raise PngProblem("corrupt PNG (first chunk is not IHDR)")
        if kind == b"IHDR":
            header = struct.unpack(">IIBB", body[:10])
        elif kind == b"tEXt" and b"\x00" in body:
            key, value = body.split(b"\x00", 1)
            text[key.decode("latin-1")] = value.decode("latin-1")
        elif kind == b"IEND":
            ended = end == len(data)
            if not ended:
                raise PngProblem(f"corrupt PNG ({len(data) - end} bytes after IEND)")
            break
        offset = end
    if header is None or not ended:
        raise PngProblem(f"truncated PNG ({len(data)} bytes, no IEND chunk)")
    width, height, bit_depth, colour_type = header
    return PngInfo(int(width), int(height), int(bit_depth), int(colour_type), text)


def png_size_problem(path: str | os.PathLike, width_px: int, height_px: int) -> tuple[PngInfo | None, str | None]:
    """``(info, None)`` for a whole PNG of this size, else ``(info or None, why it cannot be used)`` (one line)."""
    try:
        info = png_info(path)
    except PngProblem as exc:
        return None, str(exc)
    except OSError as exc:
        return None, f"unreadable ({exc.strerror})"
    if (info.width_px, info.height_px) != (width_px, height_px):
        return info, f"size {info.width_px}x{info.height_px} px, the camera is {width_px}x{height_px}"
    return info, None


def with_text(png: bytes, key: str, value: str) -> bytes:
    """``png`` with a ``tEXt`` chunk ``key`` = ``value`` (Latin-1) inserted right after ``IHDR``."""
    if not png.startswith(SIGNATURE):
        raise ValueError("not a PNG")
    (ihdr_length,) = struct.unpack(">I", png[8:12])
    cut = 8 + 12 + ihdr_length
    body = key.encode("latin-1") + b"\x00" + value.encode("latin-1")
    chunk = struct.pack(">I", len(body)) + b"tEXt" + body + struct.pack(">I", zlib.crc32(b"tEXt" + body) & 0xFFFFFFFF)
    return png[:cut] + chunk + png[cut:]
