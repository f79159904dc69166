"""POST /v1/scenes: upload a scene once, refer to it by its content hash in many jobs."""
from __future__ import annotations

import base64
import binascii
from typing import Any

from fastapi import APIRouter, Body, Response
from pydantic import BaseModel, ValidationError

from renderer.mitsuba_import import Imported, import_scene
from renderer.scene import Scene, SceneError, SceneLimits, canonical_json, scene_hash
from service import keys
from service.auth import PROTECTED, Owner, owns_scene, scene_id_for
from service.deps import NO_QUERY, SettingsDep, StoreDep
from service.errors import ApiError, field_error, responses
from service.jobs import JobStore
from service.jobspec import SceneUpload
from service.settings import Settings

router = APIRouter(prefix="/v1/scenes", tags=["scenes"], **PROTECTED)


class SceneCreated(BaseModel):
    id: str
    url: str
    width: int
    height: int
    triangles: int
    warnings: list[str] = []  # what an imported scene approximates (e.g. Mitsuba's pixel filter)


def validate_scene(obj: Any, settings: Settings, loc: list) -> Scene:
    """Validate an untrusted scene document under the farm's limits; 422 naming every bad field."""
    return import_upload(obj, settings, loc).scene


def decode_meshes(meshes: dict[str, str], loc: list) -> dict[str, bytes]:
    """Uploaded mesh files, base64 -> bytes; 422 naming the file that is not base64."""
    out = {}
    for name, text in meshes.items():
        try:
            out[name] = base64.b64decode(text, validate=True)
        except (binascii.Error, ValueError):
            raise field_error(422, loc + [name], "not valid base64") from None
    return out


def import_upload(obj: Any, settings: Settings, loc: list, fmt: str = "tolfarm",
                  meshes: dict[str, str] | None = None, params: dict[str, str] | None = None) -> Imported:
    """Validate an untrusted scene in any accepted form (renderer.mitsuba_import.import_scene) with
    its uploaded meshes (base64, at `loc[:-1] + ["meshes"]`); 422 naming every bad field: the field
    path, or for Mitsuba scenes the XML line or the dict key path."""
    limits = SceneLimits(max_width=settings.max_width, max_height=settings.max_height,
                         max_triangles=settings.max_triangles)
    too_deep = deeper_than(obj, settings.max_json_depth)
    if too_deep is not None:
        raise ApiError(422, "", errors=[{"loc": loc + too_deep, "type": "scene", "msg": (
            f"nested deeper than {settings.max_json_depth} levels")}])
    files = decode_meshes(meshes or {}, loc[:-1] + ["meshes"])
    try:
        # renderable (the default): what the worker's compile_scene would refuse is refused here (an
        # all-degenerate scene was accepted, then failed in every worker), its warnings told
        imported = import_scene(obj, fmt, files, params, limits)
    except SceneError as exc:
        raise ApiError(422, "", errors=[
            {"loc": loc + ([] if path == "(document)" else path.split(".")), "msg": msg,
             "type": "scene"} for path, msg in exc.problems]) from None
    unused = [name for name in files if name not in imported.mesh_files]
    if unused:  # as an unknown field, or a Mitsuba parameter the scene does not declare, is refused
        uses = ", ".join(map(repr, imported.mesh_files)) or "none"
        raise ApiError(422, "", errors=[{"loc": loc[:-1] + ["meshes", name], "type": "unused_mesh", "msg": (
            f"no shape of the scene uses mesh file {name!r} (the files it uses: {uses})")} for name in unused])
    cam = imported.scene.camera
    if cam.width * cam.height > settings.max_pixels:
        raise ApiError(422, "", errors=[{"loc": loc + ["camera"], "type": "scene", "msg": (
            f"{cam.width} x {cam.height} = {cam.width * cam.height} pixels exceed the limit of "
            f"{settings.max_pixels}")}])
    return imported


def deeper_than(obj: Any, depth: int) -> list | None:
    """The path to the first point of `obj` nested deeper than `depth` levels, or None. Iterative,
    so a hostile document cannot exhaust the stack of the validators that walk it afterwards."""
    stack = [(obj, [])] if isinstance(obj, (dict, list)) else []
    while stack:
        node, path = stack.pop()
        if len(path) >= depth:
            return path
        items = node.items() if isinstance(node, dict) else enumerate(node)
        stack.extend((v, path + [k]) for k, v in items if isinstance(v, (dict, list)))
    return None


def store_scene(store: JobStore, scene: Scene, owner: str) -> str:
    """Store a validated scene as the owner's (service/auth.py: scene ids are per owner)."""
    if not owner:
        return store.put_scene(scene)
    sid = scene_id_for(owner, scene_hash(scene))
    store.r.set(keys.scene(sid), canonical_json(scene), ex=keys.SCENE_RETENTION)
    return sid


@router.post("", status_code=201, response_model=SceneCreated, responses=responses(400, 408, 413, 415, 422, 507),
             dependencies=[NO_QUERY])
def create_scene(store: StoreDep, settings: SettingsDep, response: Response, owner: Owner,
                 scene: dict[str, Any] = Body(description=(
                     "a scene document (docs/scene.schema.json), or a SceneUpload: {format, scene, "
                     "meshes, params} for mesh files and Mitsuba scenes"))):
    if "format" in scene or "meshes" in scene:  # a SceneUpload (a scene document has neither key)
        try:
            up = SceneUpload.model_validate(scene)
        except ValidationError as exc:
            raise ApiError(422, "", errors=[{"loc": ["body", *e["loc"]], "msg": e["msg"], "type": e["type"]}
                                            for e in exc.errors()]) from None
        imported = import_upload(up.scene, settings, ["body", "scene"], up.format, up.meshes, up.params)
    else:
        imported = import_upload(scene, settings, ["body"])
    s = imported.scene
    sid = store_scene(store, s, owner)
    response.headers["Location"] = f"/v1/scenes/{sid}"
    return SceneCreated(id=sid, url=f"/v1/scenes/{sid}", width=s.camera.width,
                        height=s.camera.height, triangles=s.triangle_count(),
                        warnings=list(imported.warnings))


# the body is raw stored JSON, not a model: its 200 was an empty schema. An object, the format
# pointed to rather than repeated (docs/scene.schema.json is the published one, kept with the renderer)
STORED_SCENE = {200: {"description": "the stored scene: a scene document (docs/scene.schema.json), its "
                                     "defaults filled in, keys sorted",
                      "content": {"application/json": {"schema": {"type": "object"}}}}}


@router.get("/{scene_id}", responses={**STORED_SCENE, **responses(404)})
def get_scene(scene_id: str, store: StoreDep, owner: Owner):
    raw = store.scene_json(scene_id) if len(scene_id) == 64 else None
    if raw is None or not owns_scene(owner, scene_id, raw):
        raise ApiError(404, f"no scene {scene_id}")
    return Response(raw, media_type="application/json")
