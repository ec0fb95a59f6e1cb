"""Files written whole, then renamed into place; names shown in messages.

An interrupted write leaves the old file (or none), never a part of one, and the
name given gets a new file: a hard link of an input (the shipped weights, a
config) is never written through, as `cv2.imwrite` or `open(path, 'wb')` would.
This module imports no JAX, so the CLI's usage errors stay fast.
"""
from __future__ import annotations

import os
import pathlib
import tempfile
from typing import BinaryIO, Callable


def shown_text(text: str, width: int = 200) -> str:
  """`text` (a name from a file or a command line) for a one-line message: cut to `width`
  characters, escaped if not printable (it may hold terminal escapes or be megabytes long)."""
  text = text[:width]
  text = text if text.isprintable() else repr(text)
  return text if len(text) <= width else text[:width] + '...'


def temporary_prefix(name: str) -> str:
  """The start of the temporary file's name beside `name` (then 8 random characters and
  `.tmp`): cut, so that it fits wherever a short name does."""
  return f'.{name[:40]}.'


def longest_name_bytes(name: str) -> int:
  """Bytes of the longer of `name` and its temporary name (both must fit the directory)."""
  return max(len(os.fsencode(name)), len(os.fsencode(temporary_prefix(name))) + 12)


def write_atomic(path, write: Callable[[BinaryIO], None]) -> None:
  """`write(f)` into a temporary file beside `path`, then renamed to exactly `path`, with
  the permissions a plain open() gives a new file (mkstemp's are 0600). A file or link
  already at `path` is replaced, not written through (its mode and link are not kept)."""
  path = pathlib.Path(path)
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=temporary_prefix(path.name), suffix='.tmp')
  try:
    umask = os.umask(0)
    os.umask(umask)
    os.fchmod(fd, 0o666 & ~umask)
    with os.fdopen(fd, 'wb') as f:
      write(f)
    os.replace(tmp, path)
  except BaseException:
    os.unlink(tmp)
    raise
