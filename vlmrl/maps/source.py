"""Find a map's OpenDRIVE file (a shipped town by name, or any .xodr path) and check that it is OpenDRIVE."""

from __future__ import annotations

import hashlib
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from vlmrl.core.errors import UserError

TOWNS_DIR = Path(__file__).resolve().parent / "towns"


@dataclass(frozen=True)
class MapSource:
    """The bytes of one OpenDRIVE file and the name it is shown under."""

    name: str
    path: Path
    data: bytes

    def sha256(self) -> str:
        """Hex SHA-256 of the file's bytes, which identify the map (not its name or path)."""
        return hashlib.sha256(self.data).hexdigest()

    def opendrive_root(self) -> ET.Element:
        """Parse and check the XML; carla.Map crashes or returns an empty map on garbage, so this runs first."""
        try:
            root = ET.fromstring(self.data)
        except ET.ParseError as exc:
            raise UserError(
                f"{self.path} is not OpenDRIVE: invalid XML ({exc}); give an ASAM OpenDRIVE .xodr file"
            ) from None
        if root.tag != "OpenDRIVE":
            raise UserError(
                f"{self.path} is not OpenDRIVE: root element is <{root.tag}>, expected <OpenDRIVE>"
            )
        if root.find("road") is None:
            raise UserError(f"{self.path} has no <road> elements: give an OpenDRIVE file with a road network")
        return root

    def text(self) -> str:
        """The file as text, for carla.Map; `UserError` when it is not UTF-8."""
        try:
            return self.data.decode("utf-8")
        except UnicodeDecodeError:
            raise UserError(f"{self.path} is not OpenDRIVE: not UTF-8 text") from None


def shipped_towns() -> list[str]:
    """Names of the towns shipped in the package (files `vlmrl/maps/towns/<name>.xodr`)."""
    return sorted(p.stem for p in TOWNS_DIR.glob("*.xodr"))


def resolve_map(name_or_path: str | Path) -> MapSource:
    """A shipped town name or a path to an .xodr file -> its source bytes."""
    arg = str(name_or_path)
    if not arg.strip():
        towns = ", ".join(shipped_towns()) or "none shipped"
        raise UserError(f"no map given: name a shipped town ({towns}) or a path to an OpenDRIVE .xodr file")
    path = Path(arg).expanduser()
    looks_like_path = isinstance(name_or_path, Path) or path.suffix != "" or "/" in arg or "\\" in arg
    shipped = TOWNS_DIR / f"{arg}.xodr"
    if not looks_like_path and shipped.is_file():
        path = shipped
    elif path.is_dir():
        found = sorted(p.name for p in path.glob("*.xodr"))[:3]
        inside = f" (it holds {', '.join(found)})" if found else ""
        raise UserError(f"map {arg!r} is a folder{inside}: give an OpenDRIVE .xodr file in it")
    elif not looks_like_path and not path.exists():
        towns = ", ".join(shipped_towns()) or "none shipped"
        raise UserError(
            f"unknown map {arg!r}: give a shipped town ({towns}) or a path to an OpenDRIVE .xodr file"
        )
    if not path.is_file():
        raise UserError(f"map file not found: {path} (give an existing OpenDRIVE .xodr file)")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise UserError(f"cannot read map file {path}: {exc.strerror}") from None
    return MapSource(name=path.stem, path=path, data=data)
