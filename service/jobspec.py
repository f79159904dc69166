"""What a job asks for: the validated request of POST /v1/jobs, stored with the job as JSON.

The API validates a request into `JobSpec`, replaces an inline scene by its content hash
(`scene_id`), and stores `JobSpec.model_dump_json()` in the job hash; workers read it back with
`JobSpec.model_validate_json`. Every model forbids unknown fields and non-finite numbers.
"""
from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from service import keys

# The tolerance modes of the error metric (issue 3): standard error of a pixel <= t, the same
# relative to the pixel's value, and the image's expected relative MSE <= t.
TOLERANCE_MODES = ("pixel_absolute", "pixel_relative", "image_relmse")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class Tolerance(_Strict):
    mode: Literal["pixel_absolute", "pixel_relative", "image_relmse"] = Field(
        description="what `value` bounds (see the error metric)")
    value: float = Field(gt=0.0, le=1e6, description="the bound; > 0")


class PilotSettings(_Strict):
    spp: int = Field(4, ge=1, le=4096, description="pilot camera samples per pixel")


class Limits(_Strict):
    max_spp: int | None = Field(None, ge=1, description="cap on camera samples per pixel")
    max_rays: int | None = Field(None, ge=1, description="cap on the job's predicted total rays")


class JobSpec(_Strict):
    """POST /v1/jobs body. Exactly one of `scene` (inline scene JSON) and `scene_id` (a scene
    uploaded with POST /v1/scenes); exactly one of `tolerance` and `spp` (uniform sampling)."""

    scene: dict[str, Any] | None = Field(None, description="inline scene document")
    scene_id: str | None = Field(None, pattern=r"^[0-9a-f]{64}$", description="id from POST /v1/scenes")
    tolerance: Tolerance | None = None
    spp: int | None = Field(None, ge=1, description="uniform camera samples per pixel, pilot included")
    pilot: PilotSettings = PilotSettings()
    limits: Limits = Limits()
    priority: int = Field(keys.PRIORITY_DEFAULT, ge=keys.PRIORITY_MIN, le=keys.PRIORITY_MAX,
                          description="higher is taken first")
    seed: int = Field(0, ge=0, lt=2**63)
    tile_size: int = Field(32, ge=4, le=1024, description="pilot tile edge, pixels")

    @model_validator(mode="after")
    def _one_of_each(self) -> "JobSpec":
        if (self.scene is None) == (self.scene_id is None):
            raise ValueError("give exactly one of scene (inline) and scene_id")
        if (self.tolerance is None) == (self.spp is None):
            raise ValueError("give exactly one of tolerance and spp")
        if self.spp is not None:
            if self.spp < self.pilot.spp:
                raise ValueError(f"spp ({self.spp}) is below pilot.spp ({self.pilot.spp})")
            if self.limits.max_spp is not None and self.spp > self.limits.max_spp:
                raise ValueError(f"spp ({self.spp}) exceeds limits.max_spp ({self.limits.max_spp})")
        return self

    def stored(self, scene_id: str) -> "JobSpec":
        """The spec as stored with the job: the scene replaced by its id."""
        return self.model_copy(update={"scene": None, "scene_id": scene_id})
