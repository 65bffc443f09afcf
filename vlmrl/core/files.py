"""Checks on the folders and files a command will write, made before any work so a bad path costs nothing."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

from vlmrl.core.errors import UserError

FIGURE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pdf", ".svg")  # figures matplotlib writes, told by file name


def check_output_dir(out: Path, flag: str, writes: Iterable[str] = (), force: bool = False) -> None:
    """UserError unless the folder `out` (given with `flag`, e.g. "--out") exists or can be created and a
    file can be made in it, and, without `force`, none of the files `writes` names exists in it yet."""
    if out.exists() and not out.is_dir():
        raise UserError(f"{flag} {out} is a file: give a folder")
    _check_can_create(out, flag)
    if not force:
        for name in writes:
            if (out / name).exists():
                raise UserError(
                    f"{out / name} exists: pass --force to overwrite it, or choose another {flag}"
                )


def check_output_file(out: Path, flag: str, force: bool = False, suffixes: tuple[str, ...] = ()) -> Path:
    """`out` if the file (given with `flag`) can be written exactly there: not a folder, one of `suffixes`
    (lower case, e.g. ".png") when given, absent unless `force`, and its folder creatable and writable."""
    if out.is_dir():
        example = out / f"name{suffixes[0] if suffixes else ''}"
        raise UserError(f"{flag} {out} is a folder: give a file name, e.g. {example}")
    if suffixes and out.suffix.lower() not in suffixes:
        endings = ", ".join(suffixes[:-1]) + f" or {suffixes[-1]}" if len(suffixes) > 1 else suffixes[0]
        raise UserError(f"{flag} {out}: the file name must end in {endings}")
    if out.exists():
        if not force:
            raise UserError(f"{flag} {out} exists: pass --force to overwrite it, or choose another path")
        try:
            with out.open("r+b"):  # opened for writing, nothing written
                pass
        except OSError:
            raise UserError(f"cannot write {flag} {out}: the file is not writable") from None
    _check_can_create(out.parent, flag, out)
    return out


def _check_can_create(folder: Path, flag: str, shown: Path | None = None) -> None:
    """UserError unless `folder` exists or can be created and accepts a new file: the nearest existing
    ancestor is tried for real, since root passes `os.access` everywhere while read-only and virtual file
    systems still refuse. `shown` is the path the user gave (default `folder`)."""
    shown = shown if shown is not None else folder
    existing = folder
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise UserError(f"cannot create {flag} {shown}: {existing} is a file, not a folder")
    try:
        probe = tempfile.mkdtemp(prefix=".vlmrl-write-probe-", dir=existing)
    except OSError:
        raise UserError(f"cannot write to {flag} {shown}: {existing} is not writable") from None
    os.rmdir(probe)
