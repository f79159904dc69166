"""POST /v1/scenes: upload a scene once, refer to it by its content hash in many jobs."""
from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Body, Response
from pydantic import BaseModel

from renderer.scene import Scene, SceneError, SceneLimits, load_scene
from service.deps import SettingsDep, StoreDep
from service.errors import ApiError
from service.settings import Settings

router = APIRouter(prefix="/v1/scenes", tags=["scenes"])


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


@router.post("", status_code=201, response_model=SceneCreated)
def create_scene(store: StoreDep, settings: SettingsDep, response: Response,
                 scene: dict[str, Any] = Body(description="a scene document (docs/scene.schema.json)")):
    s = validate_scene(scene, settings, ["body"])
    sid = store.put_scene(s)
    response.headers["Location"] = f"/v1/scenes/{sid}"
    return SceneCreated(id=sid, url=f"/v1/scenes/{sid}", width=s.camera.width,
                        height=s.camera.height, triangles=s.triangle_count())


@router.get("/{scene_id}", responses={404: {"description": "no such scene"}})
def get_scene(scene_id: str, store: StoreDep):
    raw = store.scene_json(scene_id) if len(scene_id) == 64 else None
    if raw is None:
        raise ApiError(404, f"no scene {scene_id}")
    return Response(raw, media_type="application/json")
