"""A CSV log that a resumed run continues: SB3's CSV writer truncates its file when it opens it."""

from __future__ import annotations

from pathlib import Path

from stable_baselines3.common.logger import CSVOutputFormat


class ResumableCsvFormat(CSVOutputFormat):
    """SB3's CSV output (new keys extend the header), appending to an existing file instead of truncating."""

    def __init__(self, filename: str) -> None:
        path = Path(filename)
        if path.is_file() and path.stat().st_size > 0:
            self.file = open(path, "r+")  # noqa: SIM115  (closed by close(), as SB3's writer does)
            self.keys = self.file.readline().rstrip("\n").split(",")
            self.file.seek(0, 2)
        else:
            self.file = open(path, "w+")  # noqa: SIM115
            self.keys = []
        self.separator = ","
        self.quotechar = '"'
