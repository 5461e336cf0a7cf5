"""Split lists ``<root>/<synset>/{train,val,test}.lst``: one model id per line, in the form ONet's loader reads.

ONet's `Shapes3dDataset` parses a list with ``f.read().split('\\n')`` and keeps every piece, so a trailing newline
or a blank line becomes a model named '' and loading fails there. `format_split_list` therefore joins ids with
'\\n' and ends without one. `read_split_list` accepts that, ONet's released lists, and hand-edited ones
(trailing newline, CRLF, blank lines, spaces around ids, a UTF-8 byte-order mark).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from aonet.errors import AonetError


def format_split_list(model_ids: Iterable[str]) -> str:
    """The text of a split list: ids joined by '\\n', no trailing newline ('' for an empty split).

    Raises:
        AonetError: an id that is empty, spans lines or starts or ends with whitespace (it would not read back).
    """
    ids = [str(m) for m in model_ids]
    bad = [m for m in ids if len(m.splitlines()) != 1 or m.strip() != m]
    if bad:
        raise AonetError(
            f"split list: model id {bad[0]!r} is empty, spans lines or has surrounding whitespace"
        )
    return "\n".join(ids)


def read_split_list(path: str | os.PathLike) -> list[str]:
    """Model ids of a split list, in file order, without blank lines or surrounding whitespace.

    Raises:
        FileNotFoundError: no such file.
        AonetError: the file is not text.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise AonetError(f"{path}: not a text split list ({exc.reason} at byte {exc.start})") from None
    return [line.strip() for line in text.splitlines() if line.strip()]
