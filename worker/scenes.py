"""Per-process cache of compiled scenes, by content hash (the Embree build is cached by the same key
inside the renderer, so a worker builds each scene's BVH once)."""
from __future__ import annotations

from collections import OrderedDict

import redis

from renderer.compiled import CompiledScene
from renderer.geometry import compile_scene
from renderer.scene import Scene, SceneLimits, load_scene
from service import keys

CACHE_SIZE = 4  # scenes kept per worker process; jobs of a farm mostly share a few scenes
# The API enforced its configured limits when the scene was stored; a worker renders what it finds.
NO_LIMITS = SceneLimits(max_width=1 << 30, max_height=1 << 30, max_triangles=1 << 40)


class SceneCache:
    def __init__(self, r: redis.Redis, size: int = CACHE_SIZE):
        self.r = r
        self.size = size
        self._cache: OrderedDict[str, tuple[Scene, CompiledScene]] = OrderedDict()

    def get(self, scene_id: str) -> tuple[Scene, CompiledScene]:
        """The scene document and its compiled form; raises LookupError if Redis has no such scene."""
        if scene_id in self._cache:
            self._cache.move_to_end(scene_id)
            return self._cache[scene_id]
        raw = self.r.get(keys.scene(scene_id))
        if raw is None:
            raise LookupError(f"scene {scene_id} is not stored (expired?)")
        scene = load_scene(raw, NO_LIMITS)
        entry = (scene, compile_scene(scene, NO_LIMITS))
        self._cache[scene_id] = entry
        while len(self._cache) > self.size:
            self._cache.popitem(last=False)
        return entry
