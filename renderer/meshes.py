"""Triangle meshes from OBJ and PLY bytes (through trimesh), and `mesh_file` shapes in native scenes.

Mesh files arrive as bytes uploaded with the scene, keyed by the file name the scene uses: nothing
here opens a file, so a request can never make the service read a path it names.

A native scene may hold, besides the shapes of `renderer.scene`,

    {"type": "mesh_file", "file": "bunny.ply", "material": "white",
     "transform": [[...4 numbers], [...], [...]], "flip_normals": false}

`inline_mesh_files` replaces each by an inline `mesh` shape (world-space vertices, faces as in the
file): the stored scene, its hash and the workers never see file names. The front side is the file's
winding (after `transform`; `flip_normals` reverses it). Vertex normals in the file are ignored here
(tolfarm shades with flat face normals); the Mitsuba importer uses them for the front side
(`parse_mesh_normals`, `facing_normals`), as Mitsuba does. Polygons are triangulated by trimesh (fans).
"""
from __future__ import annotations

import io
from collections.abc import Mapping
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from renderer.scene import SceneError, SceneLimits

MESH_FORMATS = ("obj", "ply")


class MeshError(ValueError):
    """A mesh file that cannot be used; the message names the file and what is wrong."""


def mesh_format(filename: str) -> str:
    """'obj' or 'ply' from the file name's extension; MeshError otherwise."""
    ext = filename.rsplit(".", 1)[-1].lower() if "." in filename else ""
    if ext not in MESH_FORMATS:
        raise MeshError(f"mesh file {filename!r}: the extension must be .obj or .ply")
    return ext


def _check_obj_indices(data: bytes, filename: str) -> None:
    """MeshError naming the line of a face with vertex index 0: OBJ counts from 1 (negative indices
    count back from the end), and trimesh turned a 0 into a mesh of the wrong vertices."""
    for number, line in enumerate(data.decode("latin-1").splitlines(), start=1):
        parts = line.split()
        if parts and parts[0] == "f" and any(p.split("/")[0] == "0" for p in parts[1:]):
            raise MeshError(f"mesh file {filename!r}: line {number} has vertex index 0 in a face "
                            "(OBJ indices start at 1)")


def _obj_face_problem(data: bytes, filename: str) -> str | None:
    """The first face of an OBJ file that refers to a vertex the file does not have, said as its
    author reads it, or None: trimesh's own words were 'index 8 is out of bounds for axis 0 with
    size 3'. Looked for only once trimesh has failed, so a good file pays nothing for it. Counted
    over the whole file, as trimesh resolves indices (a face before its vertices is read)."""
    lines = data.decode("latin-1").splitlines()
    n = sum(1 for line in lines if line.split()[:1] == ["v"])
    has = "no vertices" if n == 0 else "1 vertex" if n == 1 else f"{n} vertices"
    face = 0
    for number, line in enumerate(lines, start=1):
        parts = line.split()
        if parts[:1] != ["f"]:
            continue
        face += 1
        for p in parts[1:]:
            try:
                i = int(p.split("/")[0])
            except ValueError:
                continue  # not an index: trimesh's message stands
            if not -n <= i <= n:
                return (f"mesh file {filename!r}: face {face} (line {number}) refers to vertex {i}, "
                        f"but the file has {has}")
    return None


def parse_mesh(data: bytes, filename: str, max_triangles: int) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices and (F, 3) int64 faces of an OBJ or PLY file's bytes, winding kept
    (no vertex merging, no reordering). MeshError if unreadable, empty, non-finite or too large."""
    vertices, faces, _ = parse_mesh_normals(data, filename, max_triangles)
    return vertices, faces


def parse_mesh_normals(data: bytes, filename: str,
                       max_triangles: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """parse_mesh's vertices and faces, and the file's (V, 3) vertex normals (None if it has none):
    Mitsuba's front side of a mesh with normals is where they point, not its winding."""
    import trimesh

    kind = mesh_format(filename)
    if kind == "obj":
        _check_obj_indices(data, filename)
    try:
        scene = trimesh.load_scene(io.BytesIO(data), file_type=kind, process=False)
    except Exception as exc:  # trimesh raises many types for malformed files; all mean "unreadable"
        problem = _obj_face_problem(data, filename) if kind == "obj" else None
        raise MeshError(problem or f"mesh file {filename!r}: not a readable {kind.upper()} file ({exc})") from None
    # the triangle meshes in the order Scene.to_mesh (trimesh.load(force="mesh")) concatenates them;
    # to_mesh itself copies and transforms each part (an OBJ's or PLY's parts sit at the identity),
    # which drops the normals read from the file
    parts = [scene.geometry[scene.graph[node][1]] for node in scene.graph.nodes_geometry]
    parts = [p for p in parts if isinstance(p, trimesh.Trimesh)]
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    faces = np.concatenate([np.zeros((0, 3), dtype=np.int64)] + [
        np.asarray(p.faces, dtype=np.int64).reshape(-1, 3) + o for p, o in zip(parts, offsets, strict=False)])
    vertices = np.concatenate([np.zeros((0, 3))] + [np.asarray(p.vertices, dtype=np.float64).reshape(-1, 3)
                                                    for p in parts])
    # trimesh keeps a file's normals in its cache and computes them on first access otherwise:
    # being in the cache before any access is the one sign that the file had them
    normals = np.concatenate([np.asarray(p.vertex_normals, dtype=np.float64) for p in parts]) \
        if parts and all("vertex_normals" in p._cache for p in parts) else None
    if len(faces) == 0:
        raise MeshError(f"mesh file {filename!r}: no triangles in it")
    if len(faces) > max_triangles:  # max_triangles: what the scene's limit leaves (it said "the limit of -6")
        raise MeshError(f"mesh file {filename!r}: {len(faces)} triangles exceed the {max(max_triangles, 0)} "
                        "left of the scene's triangle limit")
    if not np.isfinite(vertices).all():
        raise MeshError(f"mesh file {filename!r}: a vertex is NaN or infinite")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"mesh file {filename!r}: a face indexes a vertex that does not exist")
    return vertices, faces, normals


def check_normals(normals: np.ndarray, vertices: np.ndarray, filename: str) -> None:
    """MeshError unless `normals` are one finite vector per vertex: checked where they are used
    (the Mitsuba importer's front sides), not where they are ignored (native scenes, face_normals)."""
    if normals.shape != vertices.shape or not np.isfinite(normals).all():
        raise MeshError(f"mesh file {filename!r}: its vertex normals are not one finite vector per vertex")


def transformed(vertices: np.ndarray, faces: np.ndarray, matrix: np.ndarray | None,
                flip: bool, normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Vertices mapped by an affine row-major `matrix` (world = M @ [x, y, z, 1]); faces reversed
    (v0, v2, v1) when `flip`. The winding is transformed with the vertices, as it is; with vertex
    `normals`, each face is first wound to face them (`facing_normals`)."""
    m = np.eye(4) if matrix is None else np.asarray(matrix, dtype=np.float64)
    if matrix is not None:
        vertices = vertices @ m[:3, :3].T + m[:3, 3]
    if normals is not None:
        faces = facing_normals(vertices, faces, normals, m)
    if flip:
        faces = faces[:, [0, 2, 1]]
    return vertices, faces


def linear_part(matrix: np.ndarray) -> np.ndarray:
    """The 3 x 3 linear part of an affine 4 x 4 `matrix`, scaled to a largest entry of 1: its
    directions, mirroring (determinant's sign) and flatness without overflow (a scale of 1e300
    overflowed det() and normal transforms)."""
    lin = np.asarray(matrix, dtype=np.float64)[:3, :3]
    return lin / max(np.abs(lin).max(), 1e-300)


def facing_normals(world: np.ndarray, faces: np.ndarray, normals: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """`faces` of the world-space vertices `world`, each reversed where its winding normal points
    away from the mean of its vertex normals (`normals` in the file's space, mapped as normals are:
    by the inverse transpose of `matrix`). Mitsuba's front side is the shading normal's, so a file
    whose normals oppose its winding, or a mirroring transform (which turns the winding but not the
    normals), keeps Mitsuba's front. A face whose normals are perpendicular to it, or cancel, or
    that has no area, keeps its winding."""
    lin = linear_part(matrix)
    # unit normals first (zero ones stay zero): three of ~1e308 overflowed a face's sum to inf
    size = np.abs(normals).max(axis=1, keepdims=True)
    normals = np.where(size > 0, normals / np.where(size > 0, size, 1.0), 0.0)
    mapped = normals @ np.linalg.inv(lin)  # row vectors: n @ inv(A) == inv(A).T @ n
    mean = mapped[faces].sum(axis=1)
    tri = world[faces]
    winding = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    away = np.einsum("ij,ij->i", winding, mean) < 0.0
    return np.where(away[:, None], faces[:, [0, 2, 1]], faces)


def mesh_shape(vertices: np.ndarray, faces: np.ndarray, material: str) -> dict:
    """The inline `mesh` shape document of world-space vertices and faces."""
    return {"type": "mesh", "vertices": vertices.tolist(), "faces": faces.tolist(), "material": material}


_Number = Annotated[float, Field(strict=True)]  # as renderer.scene's: JSON true or "1" is not a number


class MeshFileShape(BaseModel):
    """A native scene's reference to an uploaded OBJ/PLY file (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)
    type: Literal["mesh_file"]
    file: str = Field(min_length=1, max_length=255, description="key of the uploaded mesh bytes")
    material: str
    transform: list[tuple[_Number, _Number, _Number, _Number]] | None = Field(
        None, min_length=3, max_length=4, description="row-major affine matrix, 3 or 4 rows of 4")
    flip_normals: bool = Field(False, strict=True)

    def checked_transform(self) -> np.ndarray | None:
        """The transform as a 4x4 matrix; ValueError if it is projective or singular."""
        if self.transform is None:
            return None
        m = np.eye(4)
        m[:len(self.transform)] = np.asarray(self.transform, dtype=np.float64)
        if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError("the 4th row of an affine transform must be [0, 0, 0, 1]")
        scale = np.abs(m[:3, :3]).max()
        # the determinant of the matrix over its largest entry: scale-free, as a uniform scale of
        # 1e200 or 1e-200 is not singular (scale ** 3 over- or underflowed)
        if scale == 0.0 or abs(np.linalg.det(m[:3, :3] / scale)) <= 1e-12:
            raise ValueError("the transform is singular (it flattens the mesh)")
        return m


def inline_mesh_files(doc: dict, meshes: Mapping[str, bytes],
                      limits: SceneLimits = SceneLimits()) -> dict:
    """A copy of a native scene document with every `mesh_file` shape replaced by an inline mesh.

    Raises SceneError naming `shapes.<i>` for a bad shape, a missing upload or an unreadable file."""
    shapes = doc.get("shapes") if isinstance(doc, dict) else None
    if not isinstance(shapes, list) or not any(isinstance(s, dict) and s.get("type") == "mesh_file"
                                               for s in shapes):
        return doc
    problems: list[tuple[str, str]] = []
    out = []
    budget = limits.max_triangles
    for i, s in enumerate(shapes):
        if not (isinstance(s, dict) and s.get("type") == "mesh_file"):
            out.append(s)
            continue
        try:
            shape = MeshFileShape.model_validate(s)
        except ValidationError as exc:
            problems += [(".".join(map(str, ("shapes", i, *e["loc"]))), e["msg"]) for e in exc.errors()]
            continue
        try:
            matrix = shape.checked_transform()
        except ValueError as exc:
            problems.append((f"shapes.{i}.transform", str(exc)))
            continue
        try:
            if shape.file not in meshes:
                raise MeshError(f"mesh file {shape.file!r} is missing: it was not given with the scene")
            v, f = parse_mesh(meshes[shape.file], shape.file, budget)
        except MeshError as exc:
            problems.append((f"shapes.{i}", str(exc)))
            continue
        budget -= len(f)
        out.append(mesh_shape(*transformed(v, f, matrix, shape.flip_normals), shape.material))
    if problems:
        raise SceneError(problems)
    return {**doc, "shapes": out}
