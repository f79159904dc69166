"""What a job asks for: the validated request of POST /v1/jobs, stored with the job as JSON.

The API validates a request into `JobSpec`, replaces an inline scene by its content hash
(`scene_id`), and stores `JobSpec.model_dump_json()` in the job hash; workers read it back with
`JobSpec.model_validate_json`. Every model forbids unknown fields, non-finite numbers and values of the wrong JSON type.
"""
from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from renderer.budget import MAX_TOLERANCE, MIN_TOLERANCE, check_floor
from renderer.pilot_rounds import MAX_PILOT_SPP
from service import keys

# The tolerance modes of the error metric (issue 3): standard error of a pixel <= t, the same
# relative to the pixel's value, and the image's expected relative MSE <= t.
TOLERANCE_MODES = ("pixel_absolute", "pixel_relative", "image_relmse")


class _Strict(BaseModel):
    # strict: JSON true or "4" is not a number of samples (an int still fills a float field)
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)


class Tolerance(_Strict):
    mode: Literal["pixel_absolute", "pixel_relative", "image_relmse"] = Field(
        description="what `value` bounds (see the error metric)")
    value: float = Field(gt=0.0, le=MAX_TOLERANCE, description="the bound; in [1e-30, 1e30], as for the CLI")
    floor: float | None = Field(None, description=(
        "relative modes: the pixel value (linear radiance) below which they stop being relative: "
        "pixel_relative bounds the standard error by value * max(I, floor), image_relmse divides by "
        "I^2 + floor^2. Default 0.1, for display-referred values of order 1; a scene in physical "
        "units sets it to its own dark level (renderer.budget.BudgetSettings.with_floor)"))
    verify: bool = Field(True, description=(
        "after the final stage, measure its error from the samples' own spread and, if the image "
        "falls short of the tolerance, add samples in one more round (renderer.verify)"))

    @field_validator("value")
    @classmethod
    def _value_not_below_min(cls, v: float) -> float:
        # the CLI's bound (renderer.budget.MIN_TOLERANCE): a smaller value's variance targets leave
        # float64's range; said in its words, as the floor's range is
        if v < MIN_TOLERANCE:
            raise ValueError(f"tolerance value must be at least {MIN_TOLERANCE:.0e}, got {v:.3g}")
        return v

    @field_validator("floor")
    @classmethod
    def _floor_in_range(cls, v: float | None) -> float | None:
        # said as the CLI says it (pydantic's ge/le wrote 1e-100 out as a 100-digit decimal)
        if v is not None:
            check_floor(v)
        return v

    @model_validator(mode="after")
    def _floor_of_a_relative_mode(self) -> "Tolerance":
        if self.floor is not None and self.mode == "pixel_absolute":
            raise ValueError("floor is for the relative modes (pixel_relative, image_relmse); "
                             "pixel_absolute's bound is in radiance already")
        return self


# Pilot defaults: a uniform job's pilot is a first pass of its own samples (4 per pixel, or all of
# them for spp < 4); a tolerance job's pilot measures the statistics the planner needs
# (renderer.job.JobSettings).
UNIFORM_PILOT_SPP = 4


class PilotSettings(_Strict):
    spp: int | None = Field(None, ge=1, le=MAX_PILOT_SPP, description="pilot camera samples per pixel "
                            "(default min(4, spp) for spp jobs; tolerance jobs: the first pilot round, default renderer.job.JobSettings' 4, "
                            "an image_relmse job's starting at 2 and grown to 4 where its final stage dwarfs it)")
    rates: list[int] | None = Field(None, min_length=1, max_length=16, description=(
        "tolerance jobs: pilot spawning rates m_1..m_L (integers >= 2), one per modelled level"))


class Limits(_Strict):
    max_spp: int | None = Field(None, ge=1, description="cap on camera samples per pixel")
    max_rays: int | None = Field(None, ge=1, description="cap on the job's predicted total rays")
    max_tasks: int | None = Field(None, ge=1, description=(
        "cap on the tasks of each stage (the final stage's are made coarser to fit)"))


# The forms of an inline scene (renderer.mitsuba_import.import_scene): tolfarm's own document (its
# `mesh_file` shapes name uploaded meshes), Mitsuba 3 XML text, a Mitsuba 3 dict (mi.load_dict form).
SceneFormat = Literal["tolfarm", "mitsuba_xml", "mitsuba_dict"]


class SceneUpload(_Strict):
    """POST /v1/scenes body for a scene with meshes or in a Mitsuba form (a bare tolfarm scene
    document is accepted as the body itself)."""

    format: SceneFormat = "tolfarm"
    scene: dict[str, Any] | str = Field(description="the document, or XML text for mitsuba_xml")
    meshes: dict[str, str] = Field({}, description="OBJ/PLY files by the name the scene uses, base64")
    params: dict[str, str] = Field({}, description="mitsuba_xml: values of its <default> parameters")

    @model_validator(mode="after")
    def _text_is_xml(self) -> "SceneUpload":
        if isinstance(self.scene, str) != (self.format == "mitsuba_xml"):
            raise ValueError(f"a {self.format} scene is a JSON object; only mitsuba_xml is text")
        return self


class JobSpec(_Strict):
    """POST /v1/jobs body. Exactly one of `scene` (inline scene JSON) and `scene_id` (a scene
    uploaded with POST /v1/scenes); exactly one of `tolerance` and `spp` (uniform sampling)."""

    scene: dict[str, Any] | str | None = Field(None, description=(
        "inline scene: a document (format tolfarm or mitsuba_dict) or XML text (mitsuba_xml)"))
    format: SceneFormat = Field("tolfarm", description="the form of the inline scene")
    meshes: dict[str, str] | None = Field(None, description=(
        "OBJ/PLY files the inline scene names, base64, keyed by the file name as written in the scene"))
    params: dict[str, str] | None = Field(None, description="mitsuba_xml: values of its <default> parameters")
    scene_id: str | None = Field(None, pattern=r"^[0-9a-f]{64}$", description="id from POST /v1/scenes")
    tolerance: Tolerance | None = None
    spp: int | None = Field(None, ge=1, description="uniform camera samples per pixel, pilot included")
    pilot: PilotSettings = PilotSettings()
    limits: Limits = Limits()
    priority: int = Field(keys.PRIORITY_DEFAULT, ge=keys.PRIORITY_MIN, le=keys.PRIORITY_MAX,
                          description="higher is taken first")
    seed: int = Field(0, ge=0, lt=2**63)
    tile_size: int = Field(32, ge=4, le=1024, description="pilot tile edge, pixels")
    task_rays: float | None = Field(None, ge=1e3, le=1e12, description=(
        "tolerance jobs: predicted rays per final task (default renderer.job.JobSettings.task_rays)"))

    @model_validator(mode="after")
    def _one_of_each(self) -> "JobSpec":
        if (self.scene is None) == (self.scene_id is None):
            raise ValueError("give exactly one of scene (inline) and scene_id")
        if self.scene is None and (self.format != "tolfarm" or self.meshes or self.params):
            raise ValueError("format, meshes and params describe an inline scene: give scene")
        if isinstance(self.scene, str) != (self.format == "mitsuba_xml") and self.scene is not None:
            raise ValueError(f"a {self.format} scene is a JSON object; only mitsuba_xml is text")
        if (self.tolerance is None) == (self.spp is None):
            raise ValueError("give exactly one of tolerance and spp")
        if self.spp is not None:
            if self.pilot.rates is not None or self.task_rays is not None:
                raise ValueError("pilot.rates and task_rays are for tolerance jobs only")
            if self.spp < self.pilot_spp:
                raise ValueError(f"spp ({self.spp}) is below pilot.spp ({self.pilot_spp})")
            if self.limits.max_spp is not None and self.spp > self.limits.max_spp:
                raise ValueError(f"spp ({self.spp}) exceeds limits.max_spp ({self.limits.max_spp})")
        else:
            self.job_settings()  # ValueError (pilot.spp < 2, bad rates) -> 422 naming the message
            # the pilot's own samples count against the cap too: a pilot.spp of 4096 under a
            # max_spp of 5 rendered all of its pilot, then failed at scheduling (session 33)
            spp, cap = self.pilot.spp, self.limits.max_spp
            if spp is not None and cap is not None and spp > cap:
                raise ValueError(f"pilot.spp ({spp}) exceeds limits.max_spp ({cap})")
        return self

    @property
    def pilot_spp(self) -> int:
        """Pilot camera samples per pixel, defaults applied."""
        if self.pilot.spp is not None:
            return self.pilot.spp
        if self.tolerance is None:
            return min(UNIFORM_PILOT_SPP, self.spp)
        from renderer.job import JobSettings
        return JobSettings.__dataclass_fields__["pilot_spp"].default

    def job_settings(self):
        """The renderer's settings of a tolerance job (renderer.job.JobSettings); the farm and the
        local renderer run the same two stages with them."""
        from renderer.budget import Tolerance as RTolerance
        from renderer.job import JobSettings
        from renderer.pilot_rounds import exact_pilot
        if self.tolerance is None:
            raise ValueError("job_settings() is for tolerance jobs")
        kw = {"tolerance": RTolerance(mode=self.tolerance.mode, value=self.tolerance.value),
              "tile": self.tile_size}
        if self.pilot.spp is not None:  # exactly this first round
            kw.update(exact_pilot(self.pilot.spp))
        if self.pilot.rates is not None:
            kw["pilot_rates"] = tuple(int(m) for m in self.pilot.rates)
        if self.task_rays is not None:
            kw["task_rays"] = float(self.task_rays)
        if self.tolerance.floor is not None:
            from renderer.budget import BudgetSettings
            kw["budget"] = BudgetSettings.with_floor(self.tolerance.floor)
        if not self.tolerance.verify:
            from renderer.verify import VerifySettings
            kw["verify"] = VerifySettings(enabled=False)
        return JobSettings(**kw)

    def stored(self, scene_id: str) -> "JobSpec":
        """The spec as stored with the job: the scene replaced by its id."""
        return self.model_copy(update={"scene": None, "scene_id": scene_id, "format": "tolfarm",
                                       "meshes": None, "params": None})
