"""CSV logs that a resumed run continues: SB3's CSV writer truncates its file when it opens it and
rewrites it in place when a new key appears; here the file is appended to and rewritten atomically, and
`trim_csv` drops the rows a crashed run wrote past its last checkpoint (the resumed run writes them again).
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Any

from stable_baselines3.common.logger import CSVOutputFormat

STEP_COLUMN = "time/total_timesteps"  # the env step of a progress.csv row


def trim_csv(path: Path, column: str, last_step: int) -> None:
    """Keep the header and the rows of the CSV log `path` whose `column` is at most `last_step`, dropping
    a row cut short by a crash; rewritten atomically, and only when something is dropped."""
    if not path.is_file():
        return
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    if not lines:
        return
    header = next(csv.reader([lines[0]]))
    if column not in header:
        return
    index = len(header), header.index(column)
    kept = [lines[0]] + [line for line in lines[1:] if _row_within(line, index, last_step)]
    if len(kept) < len(lines):
        _replace(path, "".join(kept))


def _row_within(line: str, index: tuple[int, int], last_step: int) -> bool:
    width, column = index
    if not line.endswith("\n"):
        return False  # the write of this row was cut
    row = next(csv.reader([line]), [])
    try:
        return len(row) == width and float(row[column]) <= last_step
    except ValueError:
        return False


def _replace(path: Path, text: str) -> None:
    staging = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    staging.write_text(text)
    os.replace(staging, path)


class ResumableCsvFormat(CSVOutputFormat):
    """SB3's CSV output (new keys extend the header), appending to an existing file instead of
    truncating it, and extending the header by an atomic rewrite rather than in place."""

    def __init__(self, filename: str) -> None:
        self.path = Path(filename)
        self.file = open(self.path, "a+")  # noqa: SIM115  (closed by close(), as SB3's writer does)
        self.file.seek(0)
        first = self.file.readline()
        self.keys = next(csv.reader([first])) if first.strip() else []
        self.file.seek(0, io.SEEK_END)
        self.separator = ","
        self.quotechar = '"'

    def write(
        self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0
    ) -> None:
        """One row; keys not seen before first extend the header (every earlier row padded)."""
        extra = [
            key for key in key_values if key not in self.keys and "csv" not in (key_excluded.get(key) or ())
        ]
        if extra:
            self.file.seek(0)
            rows = self.file.read().splitlines()[1:]
            padding = self.separator * len(extra)
            self.keys.extend(extra)
            header = self.separator.join(self.keys)
            self.file.close()
            _replace(self.path, "".join(f"{line}\n" for line in [header, *(row + padding for row in rows)]))
            self.file = open(self.path, "a+")  # noqa: SIM115
        super().write(key_values, key_excluded, step)
