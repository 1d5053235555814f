"""Putting a finished output folder in place of an earlier one without losing either."""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def replace_folder(tmp: Path, out: Path) -> None:
    """Rename the finished folder ``tmp`` to ``out``. An earlier ``out`` is moved aside first and
    deleted only once the new folder is in place; it is put back if the rename fails."""
    if not out.exists():
        os.replace(tmp, out)
        return
    old = out.with_name(f".{out.name}.old-{os.getpid()}")
    shutil.rmtree(old, ignore_errors=True)
    out.rename(old)
    try:
        os.replace(tmp, out)
    except BaseException:
        old.rename(out)  # the earlier folder stays where it was
        raise
    shutil.rmtree(old, ignore_errors=True)
