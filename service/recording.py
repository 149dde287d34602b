"""Record every input record on the wire, and read it back in the same order.

File format: a msgpack stream; the first object is a header map ``{"format": "bslam-record",
"version": 1, ...}``, then one ``[kind, payload]`` array per input, in arrival order.
"""
from __future__ import annotations

from pathlib import Path
from typing import BinaryIO, Iterator

import msgpack

FORMAT = "bslam-record"


class Recorder:
    def __init__(self, path: str | Path, meta: dict | None = None):
        self._f: BinaryIO = open(path, "wb")
        self._f.write(msgpack.packb({"format": FORMAT, "version": 1, **(meta or {})}))
        self.count = 0

    def write(self, kind: str, payload: bytes) -> None:
        self._f.write(msgpack.packb([kind, payload], use_bin_type=True))
        self.count += 1

    def close(self) -> None:
        self._f.close()


def read(path: str | Path) -> tuple[dict, Iterator[tuple[str, bytes]]]:
    f = open(path, "rb")
    unpacker = msgpack.Unpacker(f, raw=False, max_buffer_size=64 * 1024 * 1024)
    try:
        header = next(unpacker)
    except StopIteration:
        raise ValueError(f"{path}: empty file") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ValueError(f"{path}: not a bslam recording")

    def records():
        try:
            for item in unpacker:
                if not (isinstance(item, list) and len(item) == 2 and isinstance(item[0], str)
                        and isinstance(item[1], bytes)):
                    raise ValueError(f"{path}: malformed record")
                yield item[0], item[1]
        finally:
            f.close()

    return header, records()
