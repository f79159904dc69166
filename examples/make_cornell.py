"""Write examples/cornell.json from the Cornell reference's renderer-neutral scene.json.

    python examples/make_cornell.py [path/to/scene.json] [--out examples/cornell.json]

Every shape keeps its exact world-space triangles (as an inline mesh) and its material; the light
gets its own material: the 'white' albedo plus the emitter's radiance, one-sided like every surface.
"""
from __future__ import annotations

import argparse
import json
import os
import re

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_SRC = os.path.join(HERE, "..", "tests", "data", "cornell_scene.json")


def cornell_scene(ref: dict) -> dict:
    """The tolfarm scene document of a reference scene.json (as a dict)."""
    emitters = {e["shape"]: e for e in ref["emitters"]}
    materials = {name: {"albedo": m["reflectance"]} for name, m in ref["materials"].items()}
    shapes = []
    for s in ref["shapes"]:
        material = s["material"]
        if s["name"] in emitters:
            em = emitters[s["name"]]
            material = s["name"]
            materials[material] = {"albedo": ref["materials"][s["material"]]["reflectance"],
                                   "emission": em["radiance"], "two_sided": bool(em["two_sided"])}
        shapes.append({"type": "mesh", "vertices": s["vertices"], "faces": s["faces"], "material": material})
    cam = ref["camera"]
    return {
        "description": f"{ref['name']}: {ref['description']}. Shapes in the order of scene.json: "
                       + ", ".join(s["name"] for s in ref["shapes"]),
        "camera": {"position": cam["position"], "look_at": cam["target"], "up": cam["up"],
                   "vfov_deg": cam["vertical_fov_deg"], "width": cam["width"], "height": cam["height"]},
        "materials": materials,
        "shapes": shapes,
        "environment": {"type": "black"},
        "max_depth": ref["integrator"]["max_depth"],
    }


def dumps(doc: dict) -> str:
    """Indented JSON with every innermost list (a point, a face, a colour) on one line."""
    text = json.dumps(doc, indent=1)
    return re.sub(r"\[\s+([^\[\]{}]*?)\s+\]", lambda m: "[" + re.sub(r"\s+", " ", m.group(1)) + "]", text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene_json", nargs="?", default=DEFAULT_SRC)
    ap.add_argument("--out", default=os.path.join(HERE, "cornell.json"))
    args = ap.parse_args()
    with open(args.scene_json) as fh:
        doc = cornell_scene(json.load(fh))
    with open(args.out, "w") as fh:
        fh.write(dumps(doc) + "\n")
    print(f"wrote {os.path.normpath(args.out)}: {len(doc['shapes'])} shapes")


if __name__ == "__main__":
    main()
