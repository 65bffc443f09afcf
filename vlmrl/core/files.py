"""Checks on the folders a command will write, made before any work so a bad path costs nothing."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from vlmrl.core.errors import UserError


def check_output_dir(out: Path, flag: str) -> None:
    """UserError unless the folder `out` (given with `flag`, e.g. "--out") exists or can be created, and
    a file can be made in it: the nearest existing ancestor is tried for real, since root passes
    `os.access` everywhere while read-only and virtual file systems still refuse."""
    if out.exists() and not out.is_dir():
        raise UserError(f"{flag} {out} is a file: give a folder")
    existing = out
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise UserError(f"cannot create {flag} {out}: {existing} is a file, not a folder")
    try:
        probe = tempfile.mkdtemp(prefix=".vlmrl-write-probe-", dir=existing)
    except OSError:
        raise UserError(f"cannot write to {flag} {out}: {existing} is not writable") from None
    os.rmdir(probe)
