"""POST /v1/scenes: upload a scene once, refer to it by its content hash in many jobs."""
from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Body, Response
from pydantic import BaseModel

from renderer.scene import Scene, SceneError, SceneLimits, canonical_json, load_scene, scene_hash
from service import keys
from service.auth import PROTECTED, Owner, owns_scene, scene_id_for
from service.deps import SettingsDep, StoreDep
from service.errors import ApiError, responses
from service.jobs import JobStore
from service.settings import Settings

router = APIRouter(prefix="/v1/scenes", tags=["scenes"], **PROTECTED)


class SceneCreated(BaseModel):
    id: str
    url: str
    width: int
    height: int
    triangles: int


def validate_scene(obj: Any, settings: Settings, loc: list) -> Scene:
    """Validate an untrusted scene document under the farm's limits; 422 naming every bad field."""
    limits = SceneLimits(max_width=settings.max_width, max_height=settings.max_height,
                         max_triangles=settings.max_triangles)
    too_deep = deeper_than(obj, settings.max_json_depth)
    if too_deep is not None:
        raise ApiError(422, "", errors=[{"loc": loc + too_deep, "type": "scene", "msg": (
            f"nested deeper than {settings.max_json_depth} levels")}])
    try:
        scene = load_scene(obj, limits)
    except SceneError as exc:
        raise ApiError(422, "", errors=[
            {"loc": loc + ([] if path == "(document)" else path.split(".")), "msg": msg,
             "type": "scene"} for path, msg in exc.problems]) from None
    cam = scene.camera
    if cam.width * cam.height > settings.max_pixels:
        raise ApiError(422, "", errors=[{"loc": loc + ["camera"], "type": "scene", "msg": (
            f"{cam.width} x {cam.height} = {cam.width * cam.height} pixels exceed the limit of "
            f"{settings.max_pixels}")}])
    return scene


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


@router.post("", status_code=201, response_model=SceneCreated, responses=responses(400, 413, 422))
def create_scene(store: StoreDep, settings: SettingsDep, response: Response, owner: Owner,
                 scene: dict[str, Any] = Body(description="a scene document (docs/scene.schema.json)")):
    s = validate_scene(scene, settings, ["body"])
    sid = store_scene(store, s, owner)
    response.headers["Location"] = f"/v1/scenes/{sid}"
    return SceneCreated(id=sid, url=f"/v1/scenes/{sid}", width=s.camera.width,
                        height=s.camera.height, triangles=s.triangle_count())


@router.get("/{scene_id}", responses=responses(404))
def get_scene(scene_id: str, store: StoreDep, owner: Owner):
    raw = store.scene_json(scene_id) if len(scene_id) == 64 else None
    if raw is None or not owns_scene(owner, scene_id, raw):
        raise ApiError(404, f"no scene {scene_id}")
    return Response(raw, media_type="application/json")
