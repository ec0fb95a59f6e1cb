"""Files written whole, then renamed into place.

An interrupted write leaves the old file (or none), never a part of one, and the
name given gets a new file: a hard link of an input (the shipped weights, a
config) is never written through, as `cv2.imwrite` or `open(path, 'wb')` would.
"""
from __future__ import annotations

import os
import pathlib
import tempfile
from typing import BinaryIO, Callable


def write_atomic(path, write: Callable[[BinaryIO], None]) -> None:
  """`write(f)` into a temporary file beside `path`, then renamed to exactly `path`, with
  the permissions a plain open() gives (mkstemp's are 0600)."""
  path = pathlib.Path(path)
  # The temporary name starts like the file's, cut so that it fits wherever the name does.
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f'.{path.name[:40]}.', suffix='.tmp')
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
