"""Scene files on disk for `tolfarm render` and `tolfarm submit`: the format from the file, the
meshes it names read from beside it (a local user's own files), one import for both commands.

Formats: `.xml` is Mitsuba 3 XML; a JSON object with `"type": "scene"` is a Mitsuba 3 dict; any
other JSON is a tolfarm scene (its `mesh_file` shapes name OBJ/PLY files). `--format` overrides.
"""
from __future__ import annotations

import base64
import stat
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from service.cli import CliError

FORMATS = ("tolfarm", "mitsuba_xml", "mitsuba_dict")

# the largest scene or mesh file read: 2.5x an OBJ of the farm's MAX_TRIANGLES (2M, ~400 MB as
# text), so a device or a runaway file fails here, in one line, not in a MemoryError
MAX_FILE_BYTES = 1 << 30
MAX_PROBLEMS = 10  # of a scene's, said in its one line
JSON_TYPES = {list: "an array", str: "a string", int: "a number", float: "a number", bool: "true or false",
              type(None): "null"}


def read_local_file(path: Path, what: str) -> bytes | None:
    """The bytes of a regular file of at most MAX_FILE_BYTES, None if there is no such file;
    otherwise a CliError naming `what` and why not."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    except OSError as exc:  # a name longer than the file system's limit, a path through a file
        raise CliError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    except ValueError:  # os.stat's "embedded null byte": a scene's mesh name "a\u0000.obj" (session 33)
        raise CliError(f"cannot read {what} {str(path)!r}: a file name has no NUL character") from None
    if stat.S_ISDIR(st.st_mode):
        raise CliError(f"{what} {path} is a directory, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise CliError(f"{what} {path} is not a regular file")
    if st.st_size > MAX_FILE_BYTES:
        raise CliError(f"{what} {path} is {st.st_size} bytes, over the limit of {MAX_FILE_BYTES}")
    try:
        return path.read_bytes()
    except OSError as exc:
        raise CliError(f"cannot read {what} {path}: {exc.strerror or exc}") from None


def add_scene_arguments(p) -> None:
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="scene format (default: from the file: .xml Mitsuba XML, JSON with type 'scene' a Mitsuba dict)")
    p.add_argument("-D", dest="defines", action="append", default=[], metavar="NAME=VALUE",
                   help="Mitsuba XML: value of a <default name=...> parameter (repeatable)")


class FilesNextTo(Mapping):
    """Mesh bytes by the file name the scene uses, read relative to the scene's folder when asked.

    A file that is there but cannot be read (a directory, too large, not readable) is in the
    mapping, and reading it raises the renderer's MeshError: the importer then names the shape
    that uses it, as for a file it cannot parse ('mesh file x is a directory, not a file' alone
    left the user to find which of the scene's shapes it was)."""

    def __init__(self, folder: Path):
        self.folder, self.read, self.missing = folder, {}, []

    def __getitem__(self, name: str) -> bytes:
        from renderer.meshes import MeshError

        if name not in self.read:
            try:
                data = read_local_file(self.folder / name, "mesh file")
            except CliError as exc:
                raise MeshError(str(exc)) from None
            if data is None:
                self.missing.append(str(self.folder / name))
                raise KeyError(name)
            self.read[name] = data
        return self.read[name]

    def __contains__(self, name) -> bool:
        from renderer.meshes import MeshError

        try:
            self[name]
            return True
        except KeyError:
            return False
        except MeshError:
            return True  # there, but unusable: reading it says why

    def __iter__(self):
        return iter(self.read)

    def __len__(self) -> int:
        return len(self.read)


@dataclass(frozen=True)
class SceneFile:
    format: str
    document: dict | str  # the scene as the API takes it (XML as text)
    meshes: dict[str, bytes]  # the mesh files the scene used, by the name it uses
    params: dict[str, str]  # Mitsuba XML <default> values (-D)
    imported: object  # renderer.mitsuba_import.Imported

    def upload(self) -> dict:
        """The scene fields of a POST /v1/jobs or /v1/scenes body."""
        body = {"scene": self.document, "format": self.format}
        if self.meshes:
            body["meshes"] = {k: base64.b64encode(v).decode("ascii") for k, v in self.meshes.items()}
        if self.params:
            body["params"] = self.params
        return body


def parse_defines(defines: list[str]) -> dict[str, str]:
    out = {}
    for d in defines:
        name, eq, value = d.partition("=")
        if not eq or not name:
            raise CliError(f"-D {d!r}: give NAME=VALUE")
        out[name] = value
    return out


def scene_error(path: Path, exc, tail: str = "") -> CliError:
    """A renderer.scene.SceneError about the scene file at path, as one CLI line: its first
    MAX_PROBLEMS problems with where each is, how many more, then tail (60 000 bad vertices were
    one line of 3.6 MB, session 33)."""
    shown = "; ".join(f"{w}: {m}" for w, m in exc.problems[:MAX_PROBLEMS])
    more = len(exc.problems) - MAX_PROBLEMS
    return CliError(f"{path}: {shown}" + (f"; and {more} more" if more > 0 else "") + tail)


def _xml_text(raw: bytes, path: Path) -> str:
    """An XML file's text: UTF-16 where it starts with a UTF-16 byte-order mark (as an XML parser
    reads it, and as the API takes the text; it was refused as not UTF-8), else UTF-8 (its BOM
    dropped)."""
    utf16 = raw[:2] in (b"\xff\xfe", b"\xfe\xff")
    try:
        return raw.decode("utf-16" if utf16 else "utf-8-sig")
    except UnicodeDecodeError:
        raise CliError(f"{path}: not {'UTF-16' if utf16 else 'UTF-8'} text") from None


def read_scene_file(path: Path, fmt: str | None = None, defines: list[str] | None = None,
                    renderable: bool = True) -> SceneFile:
    """Read, detect, import and validate a scene file; CliError in one line naming what is wrong.
    renderable: as renderer.mitsuba_import.import_scene (False where the scene is compiled next)."""
    from renderer.mitsuba_import import import_scene
    from renderer.scene import SceneError, parse_json

    raw = read_local_file(path, "scene file")
    if raw is None:
        raise CliError(f"scene file {path} does not exist")
    params = parse_defines(defines or [])
    if fmt is None and path.suffix.lower() == ".xml":
        fmt = "mitsuba_xml"
    if fmt == "mitsuba_xml":
        document = _xml_text(raw, path)
    else:
        try:
            document = parse_json(raw)  # also a number of 5000 digits, nesting 100 000 deep
        except SceneError as exc:
            raise CliError(f"{path}: {exc.problems[0][1]}") from None
        if not isinstance(document, dict):
            raise CliError(f"{path}: a scene is a JSON object, not {JSON_TYPES.get(type(document), 'that')}")
        if fmt is None:
            fmt = "mitsuba_dict" if document.get("type") == "scene" else "tolfarm"
    files = FilesNextTo(path.parent)
    try:
        imported = import_scene(document, fmt, files, params, renderable=renderable)
    except SceneError as exc:
        looked = f" (looked for {', '.join(files.missing)})" if files.missing else ""
        raise scene_error(path, exc, looked) from None
    return SceneFile(fmt, document, dict(files.read), params, imported)
